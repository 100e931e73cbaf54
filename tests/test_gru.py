"""The GRU local encoder (`local_encoder=gru`, Fig. 8): its loss terms against a hand computation, the
gradient routing, the RL rows' z_l from the stored state, the rollout's carried state, and a tiny compiled
run.

The env is the point robot whose episodes terminate every 7 steps (tests/test_replay.py), so the GRU state is
reset inside a slot, both in the rollout and inside a context segment.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.base import take_task
from globex_jax.config import LOSS_NAMES, ConfigError, Hyper, make_config, validate
from globex_jax.replay import transition_context
from globex_jax.rollout import make_episode_fn
from globex_jax.trainer import Trainer
from tests.test_replay import StopAtSeven

NO_POISON = {n: 0.0 for n in LOSS_NAMES}
# Two slots of context per task; 25 context rows: with whole-episode segments (S = H = 20) one full segment
# and the first 5 rows of another; with S = 6, five segments, the last cut to 1 row.
OVERRIDES = dict(local_encoder="gru", initial_steps=40, prior_steps=40, context_batch=25)


def gru_trainer(**overrides):
    env = StopAtSeven()
    cfg = make_config("point-robot", "globex", "tiny", dict(OVERRIDES, **overrides),
                      episode_length=env.episode_length)
    validate(cfg, env)
    return Trainer(cfg, env)


@pytest.fixture(scope="module")
def gru():
    """(trainer, state) after init. The parameters are then moved off those that collected the buffers, so a
    stored GRU state differs from one recomputed with the current parameters."""
    tr = gru_trainer()
    tasks = tr.env.task_banks(jax.random.PRNGKey(1), tr.cfg.num_train_tasks, tr.cfg.num_test_tasks)
    state = jax.jit(tr.init)(jax.random.PRNGKey(0), *tasks)
    moved = jax.tree.map(lambda x: x * 1.05 + 0.01, state.params)
    return tr, state.replace(params=moved)


# ---- a float64 reference of the GRU encoder, from its parameters ----------------------------------------

def _np(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


class NumpyGRU:
    """flax's GRUCell written out (r, z, n gates; h' = (1 - z) n + z h), the ReLU trunk and the head."""

    def __init__(self, params, latent_dim):
        self.p, self.L = _np(params)["params"], latent_dim

    @staticmethod
    def dense(q, x):
        return x @ q["kernel"] + q.get("bias", 0.0)

    def embed(self, c):
        i = 0
        while f"trunk_{i}" in self.p:
            c = np.maximum(self.dense(self.p[f"trunk_{i}"], c), 0.0)
            i += 1
        return c

    def cell(self, h, c):
        g, x = self.p["gru"], self.embed(c)
        sig = lambda v: 1.0 / (1.0 + np.exp(-v))  # noqa: E731
        r = sig(self.dense(g["ir"], x) + self.dense(g["hr"], h))
        z = sig(self.dense(g["iz"], x) + self.dense(g["hz"], h))
        n = np.tanh(self.dense(g["in"], x) + r * self.dense(g["hn"], h))
        return (1.0 - z) * n + z * h

    def head(self, h):
        o = self.dense(self.p["out"], h)
        return o[..., : self.L], np.maximum(np.logaddexp(0.0, o[..., self.L:]), 1e-7)

    def initial(self, context_size):
        return self.cell(np.zeros(self.p["gru"]["hr"]["kernel"].shape[0]), np.zeros(context_size))


def _kl(mu, var, mu_p, var_p):
    return 0.5 * np.sum(np.log(var_p / var) + (var + (mu - mu_p) ** 2) / var_p - 1.0)


def _segment_posteriors(g, tr, ctx):
    """Walk every segment row by row: (mu, var, mu_prev, var_prev) [M, N, L] of q_l after each row and at the
    step before it, the GRU restarting from h_{-1} at episode starts and from the stored state at a segment's
    first row otherwise."""
    c = np.asarray(transition_context(ctx, tr.use_next_obs), np.float64)  # [M, K, S, C]
    first, stored = np.asarray(ctx.is_first), np.asarray(ctx.prev_hidden, np.float64)
    M, K, S, C = c.shape
    h_init = g.initial(C)
    out = []
    for m in range(M):
        rows = []
        for k in range(K):
            h = stored[m, k, 0]
            for j in range(S):
                if first[m, k, j]:
                    h = h_init
                prev = g.head(h)
                h = g.cell(h, c[m, k, j])
                rows.append((*g.head(h), *prev))
        out.append([np.stack(x) for x in zip(*rows[: tr.cfg.context_batch])])
    return [np.stack(x) for x in zip(*out)]


@pytest.mark.parametrize("segment", [0, 6])
def test_loss_terms_against_a_hand_computation(gru, segment):
    """KL_l with the GRU's q_l at t - 1 as the prior, and L_transition decoding each row from [z_g, z_l] with
    z_l from the GRU state after that row, both against a row-by-row walk of the segments in float64."""
    tr0, state = gru
    tr = tr0 if segment == 0 else gru_trainer(local_segment=segment)
    b = jax.jit(tr.sample_batch)(state, jax.random.PRNGKey(5))
    K, S = tr.segments
    M, N, L, H = tr.cfg.meta_batch, tr.cfg.context_batch, tr.cfg.latent_dim, tr.sizes.H
    assert (K, S) == ((2, H) if segment == 0 else (5, 6)) and b.ctx.reward.shape == (M, K, S)

    # The segments are consecutive rows of one episode slot: each row's stored predecessor is the row before.
    c = np.asarray(transition_context(b.ctx, tr.use_next_obs))
    first, prev = np.asarray(b.ctx.is_first) > 0, np.asarray(b.ctx.prev_context)
    np.testing.assert_array_equal(prev[:, :, 1:][~first[:, :, 1:]], c[:, :, :-1][~first[:, :, 1:]])
    np.testing.assert_array_equal(prev[first], 0.0)
    if segment == 0:  # whole slots: each starts an episode, and StopAtSeven resets at rows 7 and 14
        np.testing.assert_array_equal(np.flatnonzero(first[0, 0]), [0, 7, 14])
    else:
        assert not first[:, :, 0].all(), "some segment should start inside an episode"

    p = state.params
    aux = tr.joint_loss(p, state.target_v, b, Hyper.from_config(tr.cfg), NO_POISON)[1][0]
    g = NumpyGRU(p["enc_l"], L)
    mu, var, mu_p, var_p = _segment_posteriors(g, tr, b.ctx)
    np.testing.assert_allclose(aux["kl_l"], _kl(mu, var, mu_p, var_p), rtol=1e-4)

    # [M, N]: the segments end to end, cut at N rows
    rows = jax.tree.map(lambda a: np.asarray(a).reshape((M, K * S) + a.shape[3:])[:, :N], b.ctx)
    mu_n, var_n = (np.asarray(x, np.float64) for x in tr.nets.enc_g.apply(
        p["enc_g"], transition_context(rows, tr.use_next_obs)))
    var_g = 1.0 / np.sum(1.0 / var_n, axis=1)
    mu_g = var_g * np.sum(mu_n / var_n, axis=1)
    z_g = mu_g + np.sqrt(var_g) * np.asarray(b.eps_g)
    z_l = mu + np.sqrt(var) * np.asarray(b.eps_l)
    z = np.concatenate([np.broadcast_to(z_g[:, None], (M, N, L)), z_l], -1)
    recon = np.asarray(tr.nets.dec.apply(p["dec"], jnp.asarray(z, jnp.float32)), np.float64)
    reward = tr.cfg.reward_scale * np.asarray(rows.reward)[..., None]
    target = np.concatenate([rows.obs, rows.action, reward], -1)
    edges = np.cumsum((0,) + tr.context_sizes)
    by_hand = sum(np.mean((recon[..., a:e] - target[..., a:e]) ** 2) for a, e in zip(edges[:-1], edges[1:]))
    np.testing.assert_allclose(aux["transition"], by_hand, rtol=1e-4)


def _zero(tree):
    return all(bool(jnp.all(x == 0)) for x in jax.tree.leaves(tree))


def _every_leaf_nonzero(tree):
    return all(bool(jnp.any(x != 0)) for x in jax.tree.leaves(tree))


def test_gradient_routing(gru):
    """As the MLP's (tests/test_trainer.py): L_Q reaches the global encoder and never the GRU, even through
    the batch's z_l; KL_l and L_transition reach every part of the GRU (trunk, cell with its recurrent
    kernels, head); L_V and L_pi reach no encoder; vCLUB's parameters only through their own loss."""
    t, st = gru
    hyper, p, key = Hyper.from_config(t.cfg), st.params, jax.random.PRNGKey(0)
    b = jax.jit(t.sample_batch)(st, key)

    def term(name, batch=b):
        return lambda params: t.joint_loss(params, st.target_v, batch, hyper, NO_POISON)[1][0][name]

    g_q = jax.grad(term("q"))(p)
    assert _zero(g_q["enc_l"]), "the local encoder must get no gradient from L_Q"
    assert not _zero(g_q["enc_g"]), "the global encoder must get gradient from L_Q"
    assert _zero(g_q["club"]) and _zero(g_q["dec"])
    # z_l and z_l' of the RL rows are stop-gradient: differentiating through the batch's sampling changes
    # nothing.
    def q_through_sampling(params):
        return term("q", t.sample_batch(st.replace(params=params), key))(params)

    g_q_sampled = jax.grad(q_through_sampling)(p)
    assert _zero(g_q_sampled["enc_l"])
    for name in ("kl_l", "transition"):
        g = jax.grad(term(name))(p)
        assert _every_leaf_nonzero(g["enc_l"]), f"{name} must reach every GRU parameter"
    assert _zero(jax.grad(term("kl_l"))(p)["enc_g"]), "KL_l is the local encoder's alone"
    assert not _zero(jax.grad(term("transition"))(p)["enc_g"])
    zg = t.joint_loss(p, st.target_v, b, hyper, NO_POISON)[1][1]

    def actor(params):
        l_pi, l_v = t.actor_losses(params["policy"], params["v"], params, b, zg, NO_POISON)
        return l_pi + l_v

    g_a = jax.grad(actor)(p)
    assert _zero(g_a["enc_l"]) and _zero(g_a["enc_g"]), "no encoder gradient from L_V or L_pi"
    g_all = jax.grad(lambda params: t.joint_loss(params, st.target_v, b, hyper, NO_POISON)[0])(p)
    assert _zero(g_all["club"]), "vCLUB parameters must change only through their own loss"
    assert _zero(jax.grad(lambda params: t.club_loss(p["club"], t.encode(params, b)))(p)), \
        "L_vCLUB trains g on stop-gradient inputs"


def test_rl_rows_take_z_l_from_the_stored_state(gru):
    """With sample_local_embedding=false the batch's z_l is [mu, var] itself: the current head on the stored
    h_{t-1} (h_{-1} from the current parameters at an episode start), and z_l' the head of
    GRU(h_{t-1}, c_t)."""
    _, st = gru
    tr = gru_trainer(sample_local_embedding=False)  # the batch's z_l reads only the encoder's parameters
    b = jax.jit(tr.sample_batch)(st, jax.random.PRNGKey(2))
    g, rb = NumpyGRU(st.params["enc_l"], tr.cfg.latent_dim), b.rl
    first = np.asarray(rb.is_first) > 0
    assert first.any() and not first.all()
    h = np.where(first[..., None], g.initial(tr.context_size), np.asarray(rb.prev_hidden, np.float64))
    np.testing.assert_allclose(b.zl, np.concatenate(g.head(h), -1), rtol=1e-4, atol=1e-6)
    h_next = g.cell(h, np.asarray(transition_context(rb, tr.use_next_obs), np.float64))
    np.testing.assert_allclose(b.zl_next, np.concatenate(g.head(h_next), -1), rtol=1e-4, atol=1e-6)


def test_rollout_carries_the_gru_state_and_resets_it():
    """An auto-resetting training slot: the stored state of step t is the GRU over the episode's contexts so
    far (h_{-1} at steps 0, 7 and 14, where StopAtSeven restarts), and the action at t was chosen with z_l
    from its head. With deterministic actions and [mu, var] inputs for both embeddings the slot is a function
    of the parameters, the task and z_g's distribution, so the actions can be recomputed."""
    tr = gru_trainer(sample_local_embedding=False, sample_global_embedding=False)
    params = tr.nets.init(jax.random.PRNGKey(0))
    task = take_task(tr.env.sample_tasks(jax.random.PRNGKey(1), 2), 0)
    L = tr.cfg.latent_dim
    mu_g, var_g = jnp.full(L, 0.3), jnp.full(L, 0.5)
    episode = jax.jit(make_episode_fn(tr.agent, deterministic=True, auto_reset=True))
    out = episode(params, task, jax.random.PRNGKey(2), mu_g, var_g).transitions
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(out.is_first)), [0, 7, 14])
    g = NumpyGRU(params["enc_l"], L)
    c = np.asarray(transition_context(out, tr.use_next_obs), np.float64)
    h_init, h = g.initial(c.shape[-1]), None
    for t in range(tr.env.episode_length):
        h = h_init if out.is_first[t] else g.cell(h, c[t - 1])
        np.testing.assert_allclose(out.prev_hidden[t], h, rtol=1e-4, atol=1e-5, err_msg=f"step {t}")
        zl = np.concatenate(g.head(np.asarray(out.prev_hidden[t], np.float64)), -1)
        s_z = jnp.concatenate([out.obs[t], mu_g, var_g, jnp.asarray(zl, jnp.float32)])
        mean = tr.nets.policy.apply(params["policy"], s_z)[0]
        np.testing.assert_allclose(out.action[t], jnp.tanh(mean), rtol=1e-4, atol=1e-5, err_msg=f"step {t}")


def test_mlp_state_has_no_recurrent_leaf():
    """local_encoder=mlp stores no GRU state: its buffers hold the same leaves as before the GRU existed."""
    from tests.conftest import tiny_config

    cfg, env = tiny_config()
    tr = Trainer(cfg, env)
    tasks = env.task_banks(jax.random.PRNGKey(1), cfg.num_train_tasks, cfg.num_test_tasks)
    st = jax.eval_shape(tr.init, jax.random.PRNGKey(0), *tasks)
    assert st.rl.data.prev_hidden is None and st.ctx.data.prev_hidden is None
    assert len(jax.tree.leaves(st.rl.data)) == 7 and tr.segments is None


@pytest.mark.parametrize("overrides,field", [
    (dict(local_encoder="lstm"), "local_encoder"),
    (dict(local_encoder="gru", local_segment=21), "local_segment"),
    (dict(local_encoder="gru", local_segment=-1), "local_segment"),
    (dict(local_segment=5), "local_segment"),  # the mlp encoder samples no segments
])
def test_bad_local_encoder_settings_name_the_field(overrides, field):
    from envs.registry import make_env

    env = make_env("point-robot")
    cfg = make_config("point-robot", "globex", "tiny", overrides, episode_length=env.episode_length)
    with pytest.raises(ConfigError, match=f"^{field}: "):
        validate(cfg, env)


@pytest.mark.slow  # the GRU's updates and rollout are checked in make test; this is the CLI around them
def test_tiny_compiled_epoch_through_the_cli(tmp_path):
    from experiments.train import main

    out = tmp_path / "gru"
    assert main(["--env", "point-robot", "--preset", "tiny", "--seeds", "0", "--epochs", "1", "--set",
                 "local_encoder=gru", "--set", "grad_steps_per_epoch=3", "--out", str(out), "--quiet"]) == 0
    assert json.load(open(out / "config.json"))["config"]["local_encoder"] == "gru"
    (row,) = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert row["grad_steps"] == 3
    for name in LOSS_NAMES:
        assert np.isfinite(row[f"loss/{name}"]), name
    assert os.path.getsize(out / "summary.json") > 0

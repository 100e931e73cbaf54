"""The epoch's fused rollout: its evaluation part is Algorithm 2 alone, its collection part Algorithm 1's
two-phase collection alone, and the epoch program holds one episode body; init's rollout: its initial part is
the prior episodes of every training task alone, and init's program holds one episode body too."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.base import num_tasks, take_task
from globex_jax import replay
from globex_jax.config import Hyper, make_config
from globex_jax.distributions import product_of_gaussians
from globex_jax.passes import initial_split, layout
from globex_jax.replay import transition_context
from globex_jax.rollout import make_episode_fn
from globex_jax.trainer import Trainer
from tests.conftest import TinySetup
from tests.test_replay import StopAtSeven


def reference_collection(tr, params, train_tasks, key):
    """The two-phase collection on its own, with the keys split as the fused rollout documents:
    (draws, prior rows [D, P * H], posterior rows [D, Q * H])."""
    cfg, s = tr.cfg, tr.sizes
    D, H, P, Q = cfg.tasks_per_epoch, s.H, s.prior_slots, s.posterior_slots
    n = max(P, Q)
    k_draw, k_passes = jax.random.split(key)
    draws = jax.random.randint(k_draw, (D,), 0, num_tasks(train_tasks))
    tasks = take_task(train_tasks, draws)
    prior_rows, out = None, []
    for phase, k in enumerate(jax.random.split(k_passes, 2)):
        def per_task(task, rows, key, phase=phase):
            def slot(i, k):
                k_ctx, k_ep = jax.random.split(k)
                if phase == 0:
                    mu, var = jnp.zeros(cfg.latent_dim), jnp.ones(cfg.latent_dim)
                else:
                    c = transition_context(replay.sample_rows(rows, k_ctx, cfg.context_batch), tr.use_next_obs)
                    mu, var = product_of_gaussians(*tr.nets.enc_g.apply(params["enc_g"], c))
                    first = cfg.first_posterior_from_prior & (i == 0)
                    mu, var = jnp.where(first, 0.0, mu), jnp.where(first, 1.0, var)
                return train_episode(tr)(params, task, k_ep, mu, var).transitions

            eps = jax.vmap(slot)(jnp.arange(n), jax.random.split(key, n))
            return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), eps)

        rows = jax.vmap(per_task)(tasks, prior_rows if phase else jnp.zeros(D), jax.random.split(k, D))
        out.append(rows)
        prior_rows = jax.tree.map(lambda x: x[:, : P * H], rows)
    return draws, jax.tree.map(lambda x: x[:, : P * H], out[0]), jax.tree.map(lambda x: x[:, : Q * H], out[1])


def reference_evaluation(tr, params, test_tasks, key):
    """Algorithm 2 on its own, one test task after another, with the keys split as the passes document: per
    test task split(key, T), per pass split(., 2), per episode split(., E) (the adaptation episode takes the
    first). Explore E episodes from the prior, infer z_g from their unmasked transitions, adapt once."""
    cfg, H = tr.cfg, tr.sizes.H
    E, L = cfg.exploration_episodes, cfg.latent_dim
    episode = make_episode_fn(tr.agent, deterministic=True, auto_reset=False)
    out = []
    for i, k in enumerate(jax.random.split(key, num_tasks(test_tasks))):
        task, (k_explore, k_adapt) = take_task(test_tasks, i), jax.random.split(k)
        prior = jnp.zeros(L), jnp.ones(L)
        explore = jax.vmap(lambda kk: episode(params, task, kk, *prior))(jax.random.split(k_explore, E))
        ctx = transition_context(explore.transitions, tr.use_next_obs).reshape(E * H, -1)
        post = product_of_gaussians(*tr.nets.enc_g.apply(params["enc_g"], ctx), mask=explore.valid.reshape(-1))
        adapt = episode(params, task, jax.random.split(k_adapt, E)[0], *post)
        out.append(dict(
            adapt_return=adapt.episode_return, explore_return=explore.episode_return,
            explore_zg_mu=jnp.broadcast_to(prior[0], (E, L)), explore_zg_var=jnp.broadcast_to(prior[1], (E, L)),
            adapt_zg_mu=post[0], adapt_zg_var=post[1],
            explore_transitions=explore.transitions, adapt_transitions=adapt.transitions,
            explore_position=explore.position, explore_valid=explore.valid,
            adapt_position=adapt.position, adapt_valid=adapt.valid,
        ))
    return jax.tree.map(lambda *a: jnp.stack(a), *out)


def train_episode(tr):
    """A training episode on its own (sampled actions, auto-reset), as the collection ran it before the passes."""
    return make_episode_fn(tr.agent, deterministic=False, auto_reset=True)


def reference_initial(tr, params, train_tasks, key):
    """The initial collection on its own, as init ran it before it rode in the passes: I prior episodes of
    every training task, keys split per task then per episode; rows [N, I * H]."""
    L, I = tr.cfg.latent_dim, tr.sizes.initial_slots

    def per_task(task, key):
        episode = train_episode(tr)
        ep = jax.vmap(lambda k: episode(params, task, k, jnp.zeros(L), jnp.ones(L)))(jax.random.split(key, I))
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), ep.transitions)

    return jax.vmap(per_task)(train_tasks, jax.random.split(key, num_tasks(train_tasks)))


def _close(a, b, what):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6, err_msg=what)


@pytest.mark.parametrize("algo,env_cls,steps", [
    ("globex", StopAtSeven, (40, 20)),  # episodes end every 7 steps: collection resets, evaluation masks
    pytest.param("pearl", None, (20, 40), marks=pytest.mark.slow),  # PEARL's variant: about 15 s, slow tier
])
def test_fused_rollout_parts_match_evaluation_and_collection_alone(algo, env_cls, steps):
    from envs.registry import make_env

    env = env_cls() if env_cls else make_env("point-robot")
    cfg = make_config("point-robot", algo, "tiny", dict(prior_steps=steps[0], posterior_steps=steps[1],
                                                         exploration_episodes=3),
                      episode_length=env.episode_length)
    tr = Trainer(cfg, env)
    params = tr.nets.init(jax.random.PRNGKey(0))
    train_tasks, test_tasks = env.task_banks(jax.random.PRNGKey(1), cfg.num_train_tasks, cfg.num_test_tasks)
    k_collect, k_eval = jax.random.PRNGKey(2), jax.random.PRNGKey(3)

    collected, results = jax.jit(tr.passes)(params, train_tasks, test_tasks, k_collect, k_eval)
    alone = jax.jit(tr.evaluate)(params, test_tasks, k_eval)  # the passes with no collection part
    ref_eval = jax.jit(lambda p, t, k: reference_evaluation(tr, p, t, k))(params, test_tasks, k_eval)
    assert set(results) == set(alone) == set(ref_eval)
    for k in ref_eval:  # the evaluation beside the collection, and alone, are each Algorithm 2 alone
        for got, what in ((results, "beside the collection"), (alone, "alone")):
            assert jax.tree.map(jnp.shape, got[k]) == jax.tree.map(jnp.shape, ref_eval[k]), (k, what)
            _close(got[k], ref_eval[k], f"{k}, evaluation {what}")
    if env_cls:  # the evaluation episodes did stop at the termination: steps after it are masked
        assert float(np.asarray(alone["adapt_valid"]).sum(-1).max()) == 7.0

    draws, prior, posterior = jax.jit(lambda p, t, k: reference_collection(tr, p, t, k))(params, train_tasks,
                                                                                        k_collect)
    np.testing.assert_array_equal(collected.draws, draws)
    _close(collected.prior, prior, "prior rows")
    _close(collected.posterior, posterior, "posterior rows")
    k_initial = jax.random.PRNGKey(4)
    only, none, initial = jax.jit(tr.init_passes)(params, train_tasks, None, k_collect, None, k_initial)
    assert none is None
    _close(only, collected, "collection with the initial episodes beside it instead of the evaluation")
    ref = jax.jit(lambda p, t, k: reference_initial(tr, p, t, k))(params, train_tasks, k_initial)
    assert jax.tree.map(jnp.shape, initial) == jax.tree.map(jnp.shape, ref)
    _close(initial, ref, "initial rows")
    if env_cls:  # auto-reset inside the collection and initial slots
        H = env.episode_length
        np.testing.assert_array_equal(np.asarray(collected.prior.is_first[0, :H]).nonzero()[0], [0, 7, 14])
        np.testing.assert_array_equal(np.asarray(initial.is_first[-1, :H]).nonzero()[0], [0, 7, 14])


@pytest.mark.parametrize("N,I", [(0, 0), (4, 3), (1, 1), (20, 2)])
def test_layout_covers_every_episode_once(N, I):
    D, P, Q, T, E = 3, 2, 4, 5, 2
    B, lay = layout(D, P, Q, T, E, N, I)
    k1, k2 = initial_split(D, P, Q, T, E, N, I)
    assert k1 + k2 == N * I and B == max(D * P + T * E + k1, D * Q + T + k2)
    assert B <= -(-(D * P + T * E + D * Q + T + N * I) // 2) or min(k1, k2) == 0  # the passes as even as possible
    n = max(P, Q)
    initial_slots, initial_tasks = [], []
    for p, (c, per, k) in enumerate(((P, E, k1), (Q, 1, k2))):
        evals = D * c + T * per
        used = evals + k
        assert list(lay["is_eval"][p, : D * c]) == [0] * (D * c) and list(lay["is_eval"][p, D * c: evals]) == [1] * (T * per)
        assert not lay["is_eval"][p, evals: used].any() and set(lay["zg"][p, evals: used]) <= {D * n + T}
        assert len(set(lay["slot"][p, :used])) == used  # no key used twice in a pass
        np.testing.assert_array_equal(lay["task"][p, D * c: evals], D + np.repeat(np.arange(T), per))
        np.testing.assert_array_equal(lay["slot"][p, : D * c], (np.arange(D)[:, None] * n + np.arange(c)).ravel())
        initial_slots += list(lay["slot"][p, evals: used])
        initial_tasks += list(lay["task"][p, evals: used])
    # Over both passes: every initial episode once, in flat order (task-major), with its training task.
    np.testing.assert_array_equal(initial_slots, D * n + T * E + np.arange(N * I))
    np.testing.assert_array_equal(initial_tasks, D + T + np.repeat(np.arange(N), I))


def _inner_jaxprs(eqn):
    """The jaxprs an equation holds (a scan's body, a cond's branches, a pjit's callee, ...)."""
    for v in eqn.params.values():
        for sub in v if isinstance(v, (tuple, list)) else (v,):
            if hasattr(sub, "jaxpr"):
                yield sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr
            elif hasattr(sub, "eqns"):
                yield sub


def _scans(jaxpr, length):
    count = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            count += 1
        count += sum(_scans(sub, length) for sub in _inner_jaxprs(eqn))
    return count


def test_epoch_program_holds_one_episode_body(tiny):
    t, H = tiny.trainer, tiny.env.episode_length
    assert H not in (tiny.cfg.grad_steps_per_epoch, tiny.cfg.tasks_per_epoch, 2)
    jaxpr = jax.make_jaxpr(t.epoch)(tiny.state, Hyper.from_config(tiny.cfg), jnp.int32(0))
    assert _scans(jaxpr.jaxpr, H) == 1


def test_init_program_holds_one_episode_body(tiny):
    t, H = tiny.trainer, tiny.env.episode_length
    assert H not in (tiny.cfg.tasks_per_epoch, tiny.cfg.num_train_tasks, 2)
    jaxpr = jax.make_jaxpr(t.init)(jax.random.PRNGKey(0), tiny.train_tasks, tiny.test_tasks)
    assert _scans(jaxpr.jaxpr, H) == 1


def test_initial_rows_fill_every_training_task(tiny):
    setup = TinySetup(initial_steps=3 * tiny.env.episode_length - 1)  # three initial slots (tiny has one)
    t, state, H, I = setup.trainer, setup.state, setup.env.episode_length, setup.trainer.sizes.initial_slots
    n = num_tasks(setup.train_tasks)
    assert I == 3
    for buf in (state.rl, state.ctx):
        np.testing.assert_array_equal(np.asarray(buf.count), np.full(n, I * H))
    first = np.asarray(state.rl.data.is_first[:, : I * H])
    for task in range(n):  # the point robot never terminates: an episode starts every H rows
        np.testing.assert_array_equal(first[task].nonzero()[0], np.arange(I) * H)
    assert int(state.env_steps) == n * I * H
    # The same rows as the initial collection alone, with the key init gives it.
    k_params, k_initial = jax.random.split(setup.init_key, 4)[:2]
    ref = jax.jit(lambda p, tt, k: reference_initial(t, p, tt, k))(t.nets.init(k_params), setup.train_tasks, k_initial)
    _close(jax.tree.map(lambda a: a[:, : I * H], state.rl.data), ref, "initial rows in the RL buffer")


def _cond_branch_scans(jaxpr, length):
    """[(scans of `length` in each branch) for every `cond` in `jaxpr`, nested ones included]."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "cond":
            found.append(tuple(_scans(b.jaxpr, length) for b in eqn.params["branches"]))
        for sub in _inner_jaxprs(eqn):
            found += _cond_branch_scans(sub, length)
    return found


@pytest.mark.parametrize("eval_every", [1, 2])
def test_vmapped_epoch_chooses_the_rollout_by_a_real_cond(eval_every):
    """With eval_every > 1 the seeds-vmapped epoch (Experiment's in_axes (0, 0, None)) holds a `cond` whose two
    branches are the rollout with and without its evaluation part, each one episode body; with eval_every 1
    no `cond` holds a rollout and the program holds one episode body, as before."""
    from globex_jax.run import Experiment, make_specs
    from tests.conftest import tiny_config

    cfg, env = tiny_config(eval_every=eval_every, epochs=4)
    H = env.episode_length
    assert H not in (cfg.grad_steps_per_epoch, cfg.tasks_per_epoch, 2)
    exp = Experiment(cfg, make_specs([0, 1], {}), env)
    epoch = jax.vmap(exp.trainer.epoch, in_axes=(0, 0, None))
    jaxpr = jax.make_jaxpr(epoch)(exp.abstract_state(), exp.hyper, jnp.int32(0)).jaxpr
    rollouts = [c for c in _cond_branch_scans(jaxpr, H) if any(c)]
    if eval_every == 1:
        assert rollouts == [] and _scans(jaxpr, H) == 1
    else:  # a real cond: a cond on a batched predicate would have become a select of both branches
        assert rollouts == [(1, 1)] and _scans(jaxpr, H) == 2


def _scan_eqns(jaxpr, length):
    """The scan equations of that length in a jaxpr, nested ones included."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            yield eqn
        for sub in _inner_jaxprs(eqn):
            yield from _scan_eqns(sub, length)


def test_batched_as_changes_no_value_and_the_vmapped_episodes_carry_starts_batched(tiny):
    """rollout.batched_as ties a tree to a key at trace time: every bit stays (-0.0, NaN, ints, bools), and under
    vmap its constant leaves come out batched. The episode's scan carry is tied so, so that the scan's batching
    rule finds it batched on entry (no second batching of the body) under the vmap over episodes."""
    from globex_jax.rollout import batched_as

    tree = {"f": jnp.array([-0.0, jnp.nan, 1.5, -jnp.inf]), "i": jnp.arange(3, dtype=jnp.int32),
            "b": jnp.array([True, False])}
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    same = jax.jit(batched_as)(tree, keys[0])
    for name, value in tree.items():
        assert np.asarray(same[name]).tobytes() == np.asarray(value).tobytes(), name
    jaxpr = jax.make_jaxpr(jax.vmap(lambda k: batched_as(tree, k)))(keys)
    assert all(v.aval.shape[0] == 4 for v in jaxpr.jaxpr.outvars)  # batched, not broadcast afterwards

    episode = make_episode_fn(tiny.trainer.agent, deterministic=False, auto_reset=True)
    L = tiny.cfg.latent_dim
    vmapped = jax.vmap(lambda k: episode(tiny.state.params, take_task(tiny.train_tasks, 0), k, jnp.zeros(L),
                                         jnp.ones(L)))
    (scan,) = _scan_eqns(jax.make_jaxpr(vmapped)(keys).jaxpr, tiny.env.episode_length)
    n_consts, n_carry = scan.params["num_consts"], scan.params["num_carry"]
    carry_in = scan.invars[n_consts:n_consts + n_carry]
    assert carry_in and all(v.aval.shape[:1] == (4,) for v in carry_in), [v.aval for v in carry_in]

"""TrainState, the fused update, collection and the compiled epoch (SPEC sections 2-3).

`make_trainer(cfg, env)` returns pure functions over one run (one seed, one sweep
member). `jax.vmap` over a stacked TrainState and stacked `Hyper` runs seeds and
sweeps as one program; the epoch index stays unbatched so the evaluation `cond`
is a real branch.

An epoch's evaluation and the next epoch's collection use the same parameters, so
they run side by side (globex_jax/passes.py) and the TrainState carries the rows
collected for the next epoch: init collects epoch 0's, and epoch e writes its
rows, trains, then evaluates and collects epoch e + 1's in one two-pass rollout.
With eval_every > 1 a non-evaluation epoch's rollout is the collection alone,
chosen by that `cond`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.base import MetaEnv, num_tasks
from globex_jax import losses, replay
from globex_jax.config import LOSS_NAMES, Config, Hyper, slots, use_next_obs
from globex_jax.distributions import (
    embedding_input,
    product_of_gaussians,
    tanh_gaussian_sample,
)
from globex_jax.evaluate import make_chained_evaluate, make_evaluate, summarize, summary_keys
from globex_jax.networks import Networks, gru_head, gru_initial, gru_segments, gru_step
from globex_jax.passes import Collected, make_passes
from globex_jax.replay import Buffer, transition_context
from globex_jax.rollout import Agent

GROUPS = ("encoder", "q", "v", "policy", "club")
_adam = optax.scale_by_adam()


@struct.dataclass
class TrainState:
    params: dict
    target_v: Any
    opt: dict  # group -> Adam state
    rl: Buffer
    ctx: Buffer
    train_tasks: Any
    test_tasks: Any
    key: jax.Array
    env_steps: jax.Array
    grad_steps: jax.Array
    evictions: jax.Array
    pending: Collected  # this epoch's collection, made with the parameters the previous epoch ended with


def group_params(params: dict) -> dict:
    """Parameters by optimiser group: encoders + decoder, Q1 + Q2, V, policy, vCLUB."""
    enc = {k: params[k] for k in ("enc_g", "enc_l", "dec") if k in params}
    groups = dict(encoder=enc, q={"q1": params["q1"], "q2": params["q2"]}, v=params["v"], policy=params["policy"])
    if "club" in params:
        groups["club"] = params["club"]
    return groups


def adam_step(params, grads, opt_state, lr):
    """One Adam step with a traced learning rate (so lr can be vmapped)."""
    updates, opt_state = _adam.update(grads, opt_state, params)
    return jax.tree.map(lambda p, u: p - lr * u, params, updates), opt_state


@struct.dataclass
class Batch:
    """One training step's data: context rows [M, N], RL rows [M, B], noise, and stop-gradient z_l.

    With the GRU local encoder the context is K segments of S consecutive rows per task, [M, K, S]
    (`Trainer.context_rows` gives its first N rows, [M, N]: the context batch).
    """

    ctx: Any
    rl: Any
    eps_g: jax.Array  # [M, L]: one z_g sample per task per step, shared by every loss
    eps_l: jax.Array  # [M, N, L]
    zl: jax.Array  # [M, B, .] z_l ~ q_l(.|c_{t-1}) of the RL rows
    zl_next: jax.Array  # [M, B, .] z_l' ~ q_l(.|c_t)
    key_pi: jax.Array


class Sizes(NamedTuple):
    H: int
    prior_slots: int
    posterior_slots: int
    initial_slots: int
    rl_capacity: int
    ctx_capacity: int


def sizes_for(cfg: Config, env: MetaEnv) -> Sizes:
    H = env.episode_length
    p, q, i = slots(cfg.prior_steps, H), slots(cfg.posterior_steps, H), slots(cfg.initial_steps, H)
    rl_cap = replay.rl_capacity(i * H, (p + q) * H, cfg.epochs, cfg.tasks_per_epoch, cfg.num_train_tasks)
    return Sizes(H, p, q, i, rl_cap, max(i, p) * H)


class Trainer:
    """Pure functions of one run: init, update, collect, evaluate, epoch."""

    def __init__(self, cfg: Config, env: MetaEnv):
        self.cfg, self.env = cfg, env
        self.globex = cfg.algo == "globex"
        self.use_next_obs = use_next_obs(cfg, env)
        O, A = env.obs_size, env.action_size
        self.context_sizes = (O, A, 1) + ((O,) if self.use_next_obs else ())
        self.context_size = sum(self.context_sizes)
        self.nets = Networks(cfg, O, A, self.context_size)
        self.agent = Agent(cfg, self.nets, env, self.use_next_obs)
        self.sizes = sizes_for(cfg, env)
        # The GRU's context batch: K segments of S steps per task, the first N = context_batch rows kept.
        self.gru = self.nets.gru
        S = (cfg.local_segment or env.episode_length) if self.gru else 0
        self.segments = (-(-cfg.context_batch // S), S) if self.gru else None
        s, D = self.sizes, cfg.tasks_per_epoch
        self.passes = make_passes(self.agent, D, s.prior_slots, s.posterior_slots, cfg.num_test_tasks)
        # With eval_every > 1 a non-evaluation epoch's rollout is the collection alone: the same passes with no
        # evaluation part (each part gives what it would give alone, so the collection is the same).
        self.collect_passes = (make_passes(self.agent, D, s.prior_slots, s.posterior_slots, 0)
                               if cfg.eval_every > 1 else None)
        # Init's rollout: the initial collection and epoch 0's collection, as the same two passes (one episode
        # body); the initial episodes ride in pass 1 beside the collection's prior episodes.
        self.init_passes = make_passes(self.agent, D, s.prior_slots, s.posterior_slots, 0, s.initial_slots)
        # Algorithm 2 on its own (the epoch runs it inside self.passes): for trajectory plots, probes and tests.
        self.evaluate = make_evaluate(self.agent)
        # eval_belief=chain is sequential over test tasks: run beside the epochs (globex_jax/run.py), not in
        # them.
        self.evaluate_chained = make_chained_evaluate(self.agent)

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array, train_tasks, test_tasks) -> TrainState:
        """Networks, optimisers, buffers, the initial collection (prior z_g) for every training task, and
        epoch 0's collection (pending, written by epoch 0)."""
        s = self.sizes
        k_params, k_collect, k_first, key = jax.random.split(key, 4)
        params = self.nets.init(k_params)
        opt = {g: _adam.init(p) for g, p in group_params(params).items()}
        n = num_tasks(train_tasks)
        O, A, C = self.env.obs_size, self.env.action_size, self.context_size
        W = self.nets.hidden_size
        rl = replay.empty_buffer(n, s.rl_capacity, O, A, C, W)
        ctx = replay.empty_buffer(n, s.ctx_capacity, O, A, C, W)
        pending, _, rows = self.init_passes(params, train_tasks, None, k_first, None, k_collect)
        rl, ctx = replay.fill(rl, rows), replay.fill(ctx, rows)
        return TrainState(
            params=params, target_v=params["v"], opt=opt, rl=rl, ctx=ctx,
            train_tasks=train_tasks, test_tasks=test_tasks, key=key,
            env_steps=jnp.asarray(n * s.initial_slots * s.H, jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32), evictions=jnp.zeros((), jnp.int32), pending=pending,
        )

    # -------------------------------------------------------------- collect
    def write(self, state: TrainState) -> TrainState:
        """Algorithm 1's buffer writes for one epoch's collection (`state.pending`, `tasks_per_epoch` draws).

        Each draw appends its prior rows, then its posterior rows, to its task's RL buffer, and its prior
        rows replace the task's context buffer; a task drawn twice keeps its last draw's.
        """
        s, pending = self.sizes, state.pending

        def write(bufs, x):
            rl, ctx, evicted = bufs
            task, pr, po = x
            both = jax.tree.map(lambda a, b: jnp.concatenate([a, b], 0), pr, po)
            rl, ev = replay.insert(rl, task, both)
            return (rl, replay.replace(ctx, task, pr), evicted + ev), None

        xs = (pending.draws, pending.prior, pending.posterior)
        (rl, ctx, evicted), _ = jax.lax.scan(write, (state.rl, state.ctx, state.evictions), xs)
        steps = self.cfg.tasks_per_epoch * (s.prior_slots + s.posterior_slots) * s.H
        return state.replace(rl=rl, ctx=ctx, evictions=evicted, env_steps=state.env_steps + steps)

    def rollout(self, state: TrainState, epoch_idx: jax.Array):
        """The next epoch's collection, beside this epoch's evaluation (Algorithm 2) on an evaluation epoch.

        Returns (state with the new pending collection, the evaluation summary: adapt_return, adapt_return_std
        and explore_return, zeros on a non-evaluation epoch). With eval_every == 1 every epoch evaluates: one
        rollout of both parts, no `cond`. With eval_every > 1 a `lax.cond` on `is_eval_epoch` is around the
        rollout: an evaluation epoch runs both parts and summarizes, any other epoch runs the collection alone
        (`collect_passes`, static episode flags), so its evaluation episodes are not run. Both branches split
        the same keys, so the collection does not depend on the branch taken. epoch_idx must stay unbatched
        under vmap, so that the `cond` stays a real branch.
        """
        key, k_collect, k_eval = jax.random.split(state.key, 3)
        args = (state.params, state.train_tasks, state.test_tasks, k_collect, k_eval)

        def zeros():  # the summary of a non-evaluation epoch
            return {k: jnp.zeros(()) for k in summary_keys(self.env)}

        def evaluate_and_collect(a):
            pending, results = self.passes(*a)
            return pending, summarize(results)

        if self.collect_passes is None:  # eval_every == 1: every epoch evaluates, one episode body
            pending, ev = evaluate_and_collect(args)
        else:
            pending, ev = jax.lax.cond(is_eval_epoch(epoch_idx, self.cfg), evaluate_and_collect,
                                       lambda a: (self.collect_passes(*a)[0], zeros()), args)
        return state.replace(key=key, pending=pending), ev

    # --------------------------------------------------------------- update
    def sample_batch(self, state: TrainState, key: jax.Array) -> Batch:
        """A meta-batch: tasks uniformly with replacement, then each task's context and RL rows."""
        cfg = self.cfg
        M, N, B, L = cfg.meta_batch, cfg.context_batch, cfg.batch_size, cfg.latent_dim
        ks = jax.random.split(key, 7)
        tasks = jax.random.randint(ks[0], (M,), 0, num_tasks(state.train_tasks))
        rb = replay.sample(state.rl, ks[2], tasks, B)
        if self.gru:
            zl, zl_next = self.gru_rl_local(state.params, rb, ks[5], jax.random.fold_in(ks[5], 1))
        else:
            zl, zl_next = self.mlp_rl_local(state.params, rb, ks[5], jax.random.fold_in(ks[5], 1))
        if self.globex and cfg.local_init == "normal":
            fresh = embedding_input(ks[6], jnp.zeros((M, B, L)), jnp.ones((M, B, L)), cfg.sample_local_embedding)
            zl = jnp.where(rb.is_first[..., None] > 0, fresh, zl)
        if self.gru:  # the context batch: whole segments of consecutive rows (README, the GRU local encoder)
            ctx = replay.sample_segments(state.ctx, ks[1], tasks, *self.segments, self.sizes.H)
        else:
            ctx = replay.sample(state.ctx, ks[1], tasks, N)
        return Batch(
            ctx=ctx, rl=rb,
            eps_g=jax.random.normal(ks[3], (M, L)), eps_l=jax.random.normal(ks[4], (M, N, L)),
            zl=jax.lax.stop_gradient(zl), zl_next=jax.lax.stop_gradient(zl_next),
            key_pi=jax.random.fold_in(ks[6], 1),
        )

    def mlp_rl_local(self, params, rb, key, key_next):
        """The RL rows' z_l ~ q_l(.|c_{t-1}) and z_l' ~ q_l(.|c_t) [M, B, .] with the MLP local encoder (empty for
        PEARL; the batch stops their gradient). With `paired_encoders`, q_l runs once over both contexts' rows."""
        c_next = transition_context(rb, self.use_next_obs)
        if not self.cfg.paired_encoders:
            return (self.agent.local_from_context(params, key, rb.prev_context),
                    self.agent.local_from_context(params, key_next, c_next))
        mu, var = self.nets.enc_l.apply(params["enc_l"], jnp.stack([rb.prev_context, c_next]))
        sample = self.cfg.sample_local_embedding
        return embedding_input(key, mu[0], var[0], sample), embedding_input(key_next, mu[1], var[1], sample)

    def gru_rl_local(self, params, rb, key, key_next):
        """The RL rows' z_l and z_l' [M, B, .] with the GRU local encoder (the batch stops their gradient).

        z_l: the current head on the stored state h_{t-1} the agent acted on (h_{-1} with the current
        parameters at an episode start); z_l': the head of h_t = GRU(h_{t-1}, c_t) with the current
        parameters, the state the agent holds at s'. Recomputing h_{t-1} from the episode would need its
        earlier rows, up to H GRU steps per row (README, the GRU local encoder).
        """
        enc, p = self.nets.enc_l, params["enc_l"]
        h0 = gru_initial(enc, p, self.context_size)
        h = jnp.where(rb.is_first[..., None] > 0, h0, rb.prev_hidden)
        zl = embedding_input(key, *gru_head(enc, p, h), self.cfg.sample_local_embedding)
        h_next = gru_step(enc, p, h, transition_context(rb, self.use_next_obs))
        zl_next = embedding_input(key_next, *gru_head(enc, p, h_next), self.cfg.sample_local_embedding)
        return zl, zl_next

    def context_rows(self, ctx):
        """The context batch's rows [M, N]: the rows as sampled, or the GRU's segments [M, K, S] laid end to
        end, the last one cut short at N rows."""
        if not self.gru:
            return ctx
        N = self.cfg.context_batch
        return jax.tree.map(lambda a: a.reshape((a.shape[0], -1) + a.shape[3:])[:, :N], ctx)

    def encode(self, params, batch: Batch) -> dict:
        """Global posterior of each task's context [M, L] and per-row local posteriors [M, N, L], with
        samples.

        With the GRU also the local prior of each row, its q_l at the previous step (mu_lp, var_lp [M, N, L]).
        """
        if self.gru:
            c_seg = transition_context(batch.ctx, self.use_next_obs)  # [M, K, S, C]
            c = self.context_rows(c_seg)
        else:
            c = transition_context(batch.ctx, self.use_next_obs)
        if self.cfg.paired_encoders:
            return self._encode_paired(params, c, batch)
        mu_g, var_g = product_of_gaussians(*self.nets.enc_g.apply(params["enc_g"], c))
        out = dict(mu_g=mu_g, var_g=var_g, z_g=mu_g + jnp.sqrt(var_g) * batch.eps_g)
        if self.gru:
            # Each segment starts from the stored state before its first row (h_{-1} at an episode start).
            seq = gru_segments(self.nets.enc_l, params["enc_l"], c_seg, batch.ctx.is_first,
                               batch.ctx.prev_hidden[:, :, 0], self.context_size)
            mu_l, var_l, mu_lp, var_lp = (self.context_rows(x) for x in seq)
            out.update(mu_l=mu_l, var_l=var_l, z_l=mu_l + jnp.sqrt(var_l) * batch.eps_l,
                       mu_lp=mu_lp, var_lp=var_lp)
        elif self.globex:
            mu_l, var_l = self.nets.enc_l.apply(params["enc_l"], c)
            out.update(mu_l=mu_l, var_l=var_l, z_l=mu_l + jnp.sqrt(var_l) * batch.eps_l)
        return out

    def _encode_paired(self, params, c, batch: Batch) -> dict:
        """encode's MLP path as one vmapped GaussianEncoder over stacked parameters (q_g and q_l share the
        architecture): q_g(c), q_l(c) and, with local_prior=previous, q_l's prior q_l(c_{t-1}) (mu_lp, var_lp)."""
        prior = self.cfg.local_prior == "previous"
        nets = [params["enc_g"], params["enc_l"]] + [params["enc_l"]] * prior
        inputs = [c, c] + [batch.ctx.prev_context] * prior
        mu, var = jax.vmap(self.nets.enc_g.apply)(jax.tree.map(lambda *a: jnp.stack(a), *nets), jnp.stack(inputs))
        mu_g, var_g = product_of_gaussians(mu[0], var[0])
        out = dict(mu_g=mu_g, var_g=var_g, z_g=mu_g + jnp.sqrt(var_g) * batch.eps_g,
                   mu_l=mu[1], var_l=var[1], z_l=mu[1] + jnp.sqrt(var[1]) * batch.eps_l)
        if prior:
            out.update(mu_lp=mu[2], var_lp=var[2])
        return out

    def club_loss(self, club_params, enc: dict):
        """Eq. 4 on stop-gradient (x = z_l of each context row, y = z_g of its task)."""
        M, N, L = enc["z_l"].shape
        x = jax.lax.stop_gradient(enc["z_l"]).reshape(M * N, L)
        y = jax.lax.stop_gradient(jnp.broadcast_to(enc["z_g"][:, None], (M, N, L))).reshape(M * N, L)
        return losses.club_nll(*self.nets.club.apply(club_params, x), y)

    def rl_global(self, enc: dict):
        """What pi, Q and V see of z_g for the RL rows [M, B, .]: the sample, or [mu, var]."""
        B = self.cfg.batch_size
        zg = enc["z_g"] if self.cfg.sample_global_embedding else jnp.concatenate([enc["mu_g"], enc["var_g"]], -1)
        return jnp.broadcast_to(zg[:, None], (zg.shape[0], B, zg.shape[-1]))

    def joint_loss(self, params, target_v, batch: Batch, hyper: Hyper, poisoned: dict):
        """Encoder loss (Eqs. 1-3) + L_Q (Eq. 5) at `params`; g (params["club"]) is held fixed.

        Returns (encoder loss + L_Q, (loss terms, stop-gradient z_g input of the RL rows)).
        Only z_g carries gradient from L_Q, into the global encoder.
        """
        cfg, nets, cb, rb = self.cfg, self.nets, self.context_rows(batch.ctx), batch.rl
        enc = self.encode(params, batch)
        aux = {}
        if self.globex:
            M, N, L = enc["z_l"].shape
            z_g_rows = jnp.broadcast_to(enc["z_g"][:, None], (M, N, L))
            recon = nets.dec.apply(params["dec"], jnp.concatenate([z_g_rows, enc["z_l"]], -1))
            target = jnp.concatenate(
                [cb.obs, cb.action, hyper.reward_scale * cb.reward[..., None]]
                + ([cb.next_obs] if self.use_next_obs else []),
                -1,
            )
            aux["transition"] = losses.transition_loss(recon, target, self.context_sizes) + poisoned["transition"]
            if cfg.local_prior == "previous" and "mu_lp" in enc:  # the GRU's (or the paired encoders') q_l at t - 1
                mu_p, var_p = enc["mu_lp"], enc["var_lp"]
            elif cfg.local_prior == "previous":
                mu_p, var_p = nets.enc_l.apply(params["enc_l"], cb.prev_context)
            else:
                mu_p, var_p = jnp.zeros_like(enc["mu_l"]), jnp.ones_like(enc["var_l"])
            aux["kl_l"] = losses.kl_local(enc["mu_l"], enc["var_l"], mu_p, var_p) + poisoned["kl_l"]
            g_mu, g_logvar = nets.club.apply(jax.lax.stop_gradient(params["club"]), enc["z_l"])
            aux["mi"] = losses.mi_upper_bound(g_mu, g_logvar, enc["z_g"], cfg.mi_negatives) + poisoned["mi"]
        aux["kl_g"] = losses.kl_global(enc["mu_g"], enc["var_g"]) + poisoned["kl_g"]

        zg = self.rl_global(enc)
        sa = jnp.concatenate([rb.obs, rb.action, zg, batch.zl], -1)
        q1, q2 = self.q_pair(params, sa)
        v_next = nets.v.apply(target_v, jnp.concatenate([rb.next_obs, jax.lax.stop_gradient(zg), batch.zl_next], -1))
        q_target = jax.lax.stop_gradient(hyper.reward_scale * rb.reward + (1.0 - rb.terminal) * hyper.gamma * v_next)
        aux["q"] = losses.q_loss(q1, q2, q_target) + poisoned["q"]
        if self.globex:
            enc_loss = (
                hyper.c_trans * aux["transition"]
                + hyper.beta_g * aux["kl_g"]
                + (hyper.beta_l / cfg.context_batch) * aux["kl_l"]
                + hyper.c_mi * aux["mi"]
            )
        else:
            enc_loss = hyper.beta_g * aux["kl_g"]
        return enc_loss + aux["q"], (aux, jax.lax.stop_gradient(zg))

    def q_pair(self, params, sa):
        """(Q1(sa), Q2(sa)) from params["q1"], params["q2"]. With `paired_critics`, one vmapped apply over the two
        networks' stacked parameters: XLA then runs each layer of both as one (batched) GEMM; the stack's
        gradient hands each network its own."""
        q = self.nets.q
        if not self.cfg.paired_critics:
            return q.apply(params["q1"], sa), q.apply(params["q2"], sa)
        both = jax.tree.map(lambda a, b: jnp.stack([a, b]), params["q1"], params["q2"])
        out = jax.vmap(q.apply, in_axes=(0, None))(both, sa)
        return out[0], out[1]

    def actor_losses(self, policy_params, v_params, q_params, batch: Batch, zg_sg, poisoned: dict):
        """Eqs. 6-7 with one reparameterised a ~ pi shared by L_pi and L_V; every z is stop-gradient.

        Returns (L_pi, L_V). Differentiate L_pi w.r.t. policy_params and L_V w.r.t. v_params.
        """
        nets, rb = self.nets, batch.rl
        s_z = jnp.concatenate([rb.obs, zg_sg, batch.zl], -1)
        mean, log_std = nets.policy.apply(policy_params, s_z)
        a, log_pi = tanh_gaussian_sample(batch.key_pi, mean, log_std)
        sa = jnp.concatenate([rb.obs, a, zg_sg, batch.zl], -1)
        min_q = jnp.minimum(*self.q_pair(q_params, sa))
        l_pi = losses.policy_loss(log_pi, min_q) + poisoned["policy"]
        v_target = jax.lax.stop_gradient(min_q - log_pi)
        l_v = losses.v_loss(nets.v.apply(v_params, s_z), v_target) + poisoned["v"]
        return l_pi, l_v

    def update(self, state: TrainState, hyper: Hyper, key: jax.Array, poison=0.0):
        """One fused training step (SPEC section 2), in the code's update order.

        poison: added to the `debug_nan_loss` term (NaN injects a fault for tests; 0 otherwise).
        Returns (state, metrics keyed by loss name).
        """
        cfg = self.cfg
        batch = self.sample_batch(state, key)
        params = state.params
        poisoned = {name: (poison if name == cfg.debug_nan_loss else 0.0) for name in LOSS_NAMES}
        metrics, opt = {}, dict(state.opt)
        # 1. vCLUB step; 2. L_MI below uses the updated g.
        if self.globex:
            enc = self.encode(params, batch)
            club_l, g = jax.value_and_grad(lambda gp: self.club_loss(gp, enc) + poisoned["club"])(params["club"])
            metrics["club"] = club_l
            club_new, opt["club"] = adam_step(params["club"], g, opt["club"], hyper.lr_mi)
            params = dict(params, club=club_new)
        # 3. Encoder and Q steps from one gradient of (encoder loss + L_Q) at the pre-step parameters.
        grads, (aux, zg_sg) = jax.grad(self.joint_loss, has_aux=True)(params, state.target_v, batch, hyper, poisoned)
        metrics.update(aux)
        groups, g_groups = group_params(params), group_params(grads)
        enc_new, opt["encoder"] = adam_step(groups["encoder"], g_groups["encoder"], opt["encoder"], hyper.lr_encoder)
        q_new, opt["q"] = adam_step(groups["q"], g_groups["q"], opt["q"], hyper.lr_q)
        # 4. L_V and L_pi with the updated Q.
        (l_pi, l_v), (g_pi, g_v) = self._actor_grads(params, q_new, batch, zg_sg, poisoned)
        metrics.update(policy=l_pi, v=l_v)
        # 5. V step; 6. Polyak target V; 7. policy step.
        v_new, opt["v"] = adam_step(params["v"], g_v, opt["v"], hyper.lr_v)
        target_v = optax.incremental_update(v_new, state.target_v, hyper.tau)
        pol_new, opt["policy"] = adam_step(params["policy"], g_pi, opt["policy"], hyper.lr_policy)
        new_params = dict(params, **enc_new, **q_new, v=v_new, policy=pol_new)
        state = state.replace(params=new_params, opt=opt, target_v=target_v, grad_steps=state.grad_steps + 1)
        return state, metrics

    def _actor_grads(self, params, q_new, batch, zg_sg, poisoned):
        def l_pi(pp):
            return self.actor_losses(pp, params["v"], q_new, batch, zg_sg, poisoned)[0]

        def l_v(vp):
            return self.actor_losses(params["policy"], vp, q_new, batch, zg_sg, poisoned)[1]

        lp, gp = jax.value_and_grad(l_pi)(params["policy"])
        lv, gv = jax.value_and_grad(l_v)(params["v"])
        return (lp, lv), (gp, gv)

    # ---------------------------------------------------------------- epoch
    def loss_names(self):
        return LOSS_NAMES if self.globex else ("q", "v", "policy", "kl_g")

    def train(self, state: TrainState, hyper: Hyper, poison=0.0):
        """`grad_steps_per_epoch` fused updates in one lax.scan. Metrics: per-loss mean and first
        non-finite step (-1 if none)."""
        key, k_train = jax.random.split(state.key)
        state = state.replace(key=key)
        G = self.cfg.grad_steps_per_epoch

        def body(st, k):
            st, m = self.update(st, hyper, k, poison)
            return st, m

        state, per_step = jax.lax.scan(body, state, jax.random.split(k_train, G))
        out = {}
        for name in self.loss_names():
            vals = per_step[name]
            bad = ~jnp.isfinite(vals)
            out[f"loss/{name}"] = jnp.mean(vals)
            out[f"nonfinite_step/{name}"] = jnp.where(jnp.any(bad), jnp.argmax(bad), -1)
        return state, out

    def epoch(self, state: TrainState, hyper: Hyper, epoch_idx: jax.Array):
        """One compiled epoch: write the pending collection, train, then one rollout that collects the next
        epoch's rows and, when epoch_idx is an evaluation epoch, evaluates (`Trainer.rollout` says how; the
        training trajectory does not depend on eval_every). After the last epoch the pending collection is
        never written (and not counted in env_steps). epoch_idx is 0-based and must stay unbatched under vmap.
        """
        cfg = self.cfg
        state = self.write(state)
        poison = jnp.where(epoch_idx == cfg.debug_nan_epoch, jnp.nan, 0.0)
        state, metrics = self.train(state, hyper, poison)
        state, ev = self.rollout(state, epoch_idx)
        metrics.update(ev)
        metrics.update(env_steps=state.env_steps, grad_steps=state.grad_steps, evictions=state.evictions)
        nonfinite_params = jnp.logical_not(
            jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(state.params)]))
        )
        metrics["nonfinite_params"] = nonfinite_params
        return state, metrics


def is_eval_epoch(epoch_idx, cfg: Config):
    """Evaluate after every `eval_every`-th epoch and after the last one."""
    return ((epoch_idx + 1) % cfg.eval_every == 0) | (epoch_idx == cfg.epochs - 1)


def make_trainer(cfg: Config, env: MetaEnv) -> Trainer:
    return Trainer(cfg, env)


"""The MetaCURE family's trainer: its TrainState, fused update and compiled epoch (SPEC_METACURE sections 2-5).

One trainer runs both MetaCURE (`--algo metacure`: its SNAIL or LSTM encoder, algos/metacure/context.py) and
GLOBEX-MetaCURE (`--algo globex-metacure`: GLOBEX's global-local pair, algos/globex_metacure/context.py); they
differ only in the context model, asked through one surface. It is a sibling of globex_jax/trainer.py in the
same design, and reuses its pieces: the SAC losses (globex_jax/losses.py), the modules (globex_jax/networks.py),
the device ring buffers (globex_jax/replay.py), Adam with traced learning rates and the evaluation schedule.

As there, the TrainState carries the rows collected for the next epoch: init collects epoch 0's, and epoch e
writes its rows, trains, then evaluates and collects epoch e + 1's (algos/metacure/passes.py). With eval_every >
1, a `lax.cond` on the unbatched epoch index runs the evaluation part only on evaluation epochs.

Buffers per training task: an RL ring of rows (everything pi_e and pi collect) and an encoder ring of whole pi_e
paths (pi_e's meta-episodes only, never flushed), as in MetaCURE's code.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.base import MetaEnv, num_tasks
from globex_jax import losses, replay
from globex_jax.algos.metacure import losses as mc_losses
from globex_jax.algos.metacure.context import SequenceContext
from globex_jax.algos.metacure.networks import MetaCureNetworks
from globex_jax.algos.metacure.passes import (
    Collected,
    Rollouts,
    empty_path_buffer,
    sample_paths,
    sizes_for,
    summarize,
    summary_keys,
)
from globex_jax.config import Config, metacure_loss_names
from globex_jax.distributions import tanh_gaussian_sample
from globex_jax.replay import Buffer, Transition
from globex_jax.trainer import adam_step, is_eval_epoch

_adam = optax.scale_by_adam()
# Each side's (policy, V, Q1, Q2) parameter names, also its losses' and optimiser groups' names.
SIDES = {"pi": ("policy", "v", "q1", "q2"), "pi_e": ("policy_e", "v_e", "q1_e", "q2_e")}


@struct.dataclass
class MetaCureState:
    params: dict
    target_v: Any
    target_v_e: Any
    opt: dict  # group -> Adam state (the per-task oracles: one state per task, stacked)
    rl: Buffer
    enc: Buffer  # whole pi_e paths: leaves [task, capacity, E * H, ...]
    train_tasks: Any
    test_tasks: Any
    key: jax.Array
    env_steps: jax.Array
    grad_steps: jax.Array
    evictions: jax.Array
    pending: Collected


@struct.dataclass
class Batch:
    """One training step's data: the meta-batch's tasks [M], RL rows [M, B], context paths [M, K] (whole stored
    pi_e paths, one after another) and their first N rows, and the context model's noise."""

    tasks: jax.Array
    rl: Any
    paths: Any
    ctx: Any
    noise: dict
    key_pi: jax.Array
    key_pi_e: jax.Array


def make_context_model(cfg: Config, env: MetaEnv, dtype):
    if cfg.algo == "globex-metacure":
        from globex_jax.algos.globex_metacure.context import GlobalLocalContext

        return GlobalLocalContext(cfg, env, dtype)
    return SequenceContext(cfg, env, dtype)


def _rows(t: Transition, n: int):
    return jax.tree.map(lambda x: x[:, :n], t)


class MetaCureTrainer:
    """Pure functions of one run: init, update, write, rollout, train, epoch, evaluate."""

    def __init__(self, cfg: Config, env: MetaEnv):
        self.cfg, self.env = cfg, env
        dtype = jnp.dtype(cfg.compute_dtype)
        self.model = make_context_model(cfg, env, dtype)
        m = self.model
        self.nets = MetaCureNetworks(cfg, env.obs_size, env.action_size, m.z_size, m.belief_size,
                                     cfg.num_train_tasks, dtype)
        self.sizes = sizes_for(cfg, env)
        self.rollouts = Rollouts(cfg, env, m, self.nets, self.sizes)
        self.dynamics = cfg.consider_dynamics
        self.evaluate = self.rollouts.evaluate
        self.evaluate_chained = None  # eval_belief=chain is refused for this family (config validation)

    # ------------------------------------------------------------------ init
    def groups(self, params: dict) -> dict:
        """Parameters by optimiser group (one Adam state each)."""
        d = ("dec_r", "dec_s") if self.dynamics else ("dec_r",)
        o = ("oracle_r", "oracle_s") if self.dynamics else ("oracle_r",)
        pick = lambda keys: {k: params[k] for k in keys}  # noqa: E731
        out = dict(encoder=pick(self.model.encoder_keys), q=pick(("q1", "q2")), v=params["v"],
                   policy=params["policy"], q_e=pick(("q1_e", "q2_e")), v_e=params["v_e"],
                   policy_e=params["policy_e"], decoder=pick(d), oracle=pick(o))
        if "club" in params:
            out["club"] = params["club"]
        return out

    def _init_opt(self, params):
        opt = {}
        for g, p in self.groups(params).items():
            if g == "oracle":  # one Adam per oracle network (per_task: per task's network, stepped when drawn)
                init = jax.vmap(_adam.init) if self.nets.per_task else _adam.init
                opt[g] = {k: init(v) for k, v in p.items()}
            else:
                opt[g] = _adam.init(p)
        return opt

    def init(self, key: jax.Array, train_tasks, test_tasks) -> MetaCureState:
        """Networks, optimisers, buffers, the initial collection for every training task, and epoch 0's
        collection (pending, written by epoch 0)."""
        s = self.sizes
        k_model, k_nets, k_initial, k_collect, key = jax.random.split(key, 5)
        params = dict(self.model.init(k_model), **self.nets.init(k_nets))
        n = num_tasks(train_tasks)
        O, A, Cp = self.env.obs_size, self.env.action_size, self.model.prev_context_size
        rl = replay.empty_buffer(n, s.rl_capacity, O, A, Cp)
        row = jax.tree.map(lambda x: x[0, 0], rl.data)
        enc = empty_path_buffer(n, s.path_capacity, s.E * s.H, row)
        pending, enc, rows = self.rollouts.initial(params, train_tasks, enc, k_initial, k_collect)
        rl = replay.fill(rl, rows)
        return MetaCureState(
            params=params, target_v=params["v"], target_v_e=params["v_e"], opt=self._init_opt(params), rl=rl,
            enc=enc, train_tasks=train_tasks, test_tasks=test_tasks, key=key,
            env_steps=jnp.asarray(n * (s.X0 * s.E + s.I) * s.H, jnp.int32), grad_steps=jnp.zeros((), jnp.int32),
            evictions=jnp.zeros((), jnp.int32), pending=pending)

    # ------------------------------------------------------------------ collect
    def write(self, state: MetaCureState) -> MetaCureState:
        """One epoch's collection into the buffers: each draw appends its pi_e paths and pi rows to its task's RL
        buffer, and its pi_e paths to its task's encoder buffer."""
        s, p = self.sizes, state.pending

        def write(bufs, x):
            rl, enc, evicted = bufs
            task, explore, exploit = x
            flat = jax.tree.map(lambda e: e.reshape((e.shape[0] * e.shape[1],) + e.shape[2:]), explore)
            rl, ev_rl = replay.insert(rl, task, jax.tree.map(lambda a, b: jnp.concatenate([a, b], 0), flat, exploit))
            enc, ev_enc = replay.insert(enc, task, explore)
            return (rl, enc, evicted + ev_rl + ev_enc), None

        (rl, enc, evicted), _ = jax.lax.scan(write, (state.rl, state.enc, state.evictions),
                                             (p.draws, p.explore, p.exploit))
        steps = self.cfg.tasks_per_epoch * (s.X * s.E + self.rollouts.S) * s.H
        return state.replace(rl=rl, enc=enc, evictions=evicted, env_steps=state.env_steps + steps)

    def rollout(self, state: MetaCureState, epoch_idx: jax.Array):
        """The next epoch's collection, beside this epoch's meta-test on an evaluation epoch (as the core's
        Trainer.rollout: a `lax.cond` on the unbatched epoch index when eval_every > 1)."""
        key, k_collect, k_eval = jax.random.split(state.key, 3)
        args = (state.params, state.train_tasks, state.test_tasks, state.enc, k_collect, k_eval)

        def both(a):
            pending, results = self.rollouts.rollout(*a, evaluate=True)
            return pending, summarize(results)

        def collect_only(a):
            return self.rollouts.rollout(*a, evaluate=False)[0], {k: jnp.zeros(()) for k in summary_keys(self.env)}

        if self.cfg.eval_every == 1:
            pending, ev = both(args)
        else:
            pending, ev = jax.lax.cond(is_eval_epoch(epoch_idx, self.cfg), both, collect_only, args)
        return state.replace(key=key, pending=pending), ev

    # ------------------------------------------------------------------ update
    def sample_batch(self, state: MetaCureState, key: jax.Array) -> Batch:
        """Tasks uniformly with replacement; each task's RL rows, and a context sequence from its encoder
        buffer (MetaCURE's random_sequence: whole stored paths from their starts)."""
        cfg = self.cfg
        M, N = cfg.meta_batch, cfg.context_batch
        ks = jax.random.split(key, 6)
        tasks = jax.random.randint(ks[0], (M,), 0, num_tasks(state.train_tasks))
        paths = sample_paths(state.enc, ks[2], tasks, self.sizes.n_paths)
        return Batch(tasks=tasks, rl=replay.sample(state.rl, ks[1], tasks, cfg.batch_size), paths=paths,
                     ctx=_rows(paths, N), noise=self.model.noise(ks[3], M, N), key_pi=ks[4], key_pi_e=ks[5])

    def joint_loss(self, params, target_v, batch: Batch, hyper, poisoned: dict):
        """The context model's loss + L_Q at `params`: (total, (terms, views)). Only the latent z_j carries
        L_Q's gradient into the encoder; the same z_j is used at s' (MetaCURE's code)."""
        enc_loss, terms, views = self.model.encoder_loss(params, batch, hyper, poisoned)
        nets, rb = self.nets, batch.rl
        sa = jnp.concatenate([rb.obs, rb.action, views["z"]], -1)
        q1, q2 = nets.scalar.apply(params["q1"], sa), nets.scalar.apply(params["q2"], sa)
        v_next = nets.scalar.apply(target_v, jnp.concatenate([rb.next_obs, jax.lax.stop_gradient(views["z_next"])], -1))
        q_target = jax.lax.stop_gradient(hyper.reward_scale * rb.reward + (1.0 - rb.terminal) * hyper.gamma * v_next)
        terms["q"] = losses.q_loss(q1, q2, q_target) + poisoned["q"]
        return enc_loss + terms["q"], (terms, views)

    def actor_losses(self, policy_params, v_params, q_params, obs, latent, key, poison_pi, poison_v):
        """L_pi (with MetaCURE's regularisers) and L_V with one reparameterised a ~ pi(. | s, latent) and the
        (updated) critics; the latent (z_j for pi, b_j for pi_e) is stop-gradient here. Serves pi ([s, z]) and
        pi_e ([s, b]) alike. q_params: (Q1, Q2). Returns (L_pi, L_V)."""
        nets = self.nets
        latent = jax.lax.stop_gradient(latent)
        s_z = jnp.concatenate([obs, latent], -1)
        mean, log_std = nets.policy.apply(policy_params, s_z)
        a, log_pi = tanh_gaussian_sample(key, mean, log_std)
        sa = jnp.concatenate([obs, a, latent], -1)
        min_q = jnp.minimum(nets.scalar.apply(q_params[0], sa), nets.scalar.apply(q_params[1], sa))
        l_pi = losses.policy_loss(log_pi, min_q) + mc_losses.policy_regularizer(mean, log_std) + poison_pi
        l_v = losses.v_loss(nets.scalar.apply(v_params, s_z), jax.lax.stop_gradient(min_q - log_pi)) + poison_v
        return l_pi, l_v

    def _actor_step(self, params, opt, target, side: str, obs, latent, key, hyper, poisoned):
        """V step, Polyak target, policy step of one side, "pi" (policy, v on Q1, Q2) or "pi_e" (policy_e, v_e
        on Q1_e, Q2_e), at `params` (whose Q's are already updated)."""
        pol, v, q1, q2 = SIDES[side]
        qs = (params[q1], params[q2])
        lr = hyper.lr_policy if side == "pi" else hyper.lr_policy_e

        def l_pi(pp):
            return self.actor_losses(pp, params[v], qs, obs, latent, key, poisoned[pol], 0.0)[0]

        def l_v(vp):
            return self.actor_losses(params[pol], vp, qs, obs, latent, key, 0.0, poisoned[v])[1]

        lp, g_pi = jax.value_and_grad(l_pi)(params[pol])
        lv, g_v = jax.value_and_grad(l_v)(params[v])
        v_new, opt[v] = adam_step(params[v], g_v, opt[v], hyper.lr_v)
        target = optax.incremental_update(v_new, target, hyper.tau)
        pol_new, opt[pol] = adam_step(params[pol], g_pi, opt[pol], lr)
        return dict(params, **{v: v_new, pol: pol_new}), opt, target, {pol: lp, v: lv}

    def predictor_input(self, belief, obs, action):
        return jnp.concatenate([belief, obs, action], -1)

    def predictor_losses(self, params, belief, batch: Batch, poisoned: dict) -> dict:
        """L_Dr (and L_Ds) on the RL rows with stop-gradient beliefs b_j [M, N, belief_size]."""
        nets, rb = self.nets, batch.rl
        x = self.predictor_input(jax.lax.stop_gradient(belief), rb.obs, rb.action)
        out = {"dec_r": mc_losses.mse(nets.dec_r.apply(params["dec_r"], x)[..., 0], rb.reward) + poisoned["dec_r"]}
        if self.dynamics:
            out["dec_s"] = mc_losses.mse(nets.dec_s.apply(params["dec_s"], x), rb.next_obs) + poisoned["dec_s"]
        return out

    def oracle_loss(self, name: str, params_one, tasks, obs, action, target):
        """MSE of oracle `name` (oracle_r or oracle_s) on rows [..., N]: params_one are one task's network
        (per_task, tasks a scalar) or the one-hot network (tasks [M])."""
        net = self.nets.oracle_r if name == "oracle_r" else self.nets.oracle_s
        pred = self.nets.oracle(net, params_one, tasks, obs, action)
        return mc_losses.mse(pred[..., 0] if name == "oracle_r" else pred, target)

    def _oracle_step(self, params, opt, name, batch, target, hyper, poison):
        """One Adam step of a task oracle on the RL rows: per_task, one step per occurrence of a task in the
        meta-batch on its rows, in order (MetaCURE's per-task optimisers); one_hot, one step on all rows."""
        rb = batch.rl

        def loss(p, tasks, obs, action, y):
            return self.oracle_loss(name, p, tasks, obs, action, y) + poison

        if not self.nets.per_task:
            value, g = jax.value_and_grad(loss)(params[name], batch.tasks, rb.obs, rb.action, target)
            new, state = adam_step(params[name], g, opt["oracle"][name], hyper.lr_oracle)
            opt["oracle"] = dict(opt["oracle"], **{name: state})
            return dict(params, **{name: new}), opt, value

        # Row m's step follows the steps of its task's earlier rows: in round r every row whose task occurs r
        # times before it takes its step, one vmapped step over rows of distinct tasks, so the rounds (the largest
        # multiplicity, usually 1 to 3) give the in-order steps of MetaCURE's per-task loop.
        tasks = batch.tasks
        M = tasks.shape[0]
        rank = jnp.sum((tasks[None, :] == tasks[:, None]) & (jnp.arange(M)[None, :] < jnp.arange(M)[:, None]), 1)
        n = self.nets.num_tasks

        def one_round(r, carry):
            p_all, o_all, total = carry
            take = lambda t: jax.tree.map(lambda a: a[tasks], t)  # noqa: E731
            values, g = jax.vmap(jax.value_and_grad(loss))(take(p_all), tasks, rb.obs, rb.action, target)
            p_new, o_new = jax.vmap(adam_step, in_axes=(0, 0, 0, None))(take(p_all), g, take(o_all), hyper.lr_oracle)
            idx = jnp.where(rank == r, tasks, n)  # rows of other rounds scatter out of range: dropped
            put = lambda t, u: jax.tree.map(lambda a, b: a.at[idx].set(b, mode="drop"), t, u)  # noqa: E731
            return put(p_all, p_new), put(o_all, o_new), total + jnp.sum(jnp.where(rank == r, values, 0.0))

        p_new, o_new, total = jax.lax.fori_loop(0, jnp.max(rank) + 1, one_round,
                                                (params[name], opt["oracle"][name], jnp.zeros(())))
        opt["oracle"] = dict(opt["oracle"], **{name: o_new})
        return dict(params, **{name: p_new}), opt, total / M

    def intrinsic(self, params, tasks, rows, belief):
        """r_int of rows [M, N] (tasks [M]) under beliefs [M, N, belief_size], with the current predictors."""
        nets = self.nets
        x = self.predictor_input(belief, rows.obs, rows.action)
        dec_r = nets.dec_r.apply(params["dec_r"], x)[..., 0]
        oracle_r = nets.oracle(nets.oracle_r, params["oracle_r"], tasks, rows.obs, rows.action)[..., 0]
        if not self.dynamics:
            return mc_losses.intrinsic_reward(dec_r, oracle_r, rows.reward)
        dec_s = nets.dec_s.apply(params["dec_s"], x)
        oracle_s = nets.oracle(nets.oracle_s, params["oracle_s"], tasks, rows.obs, rows.action)
        return mc_losses.intrinsic_reward(dec_r, oracle_r, rows.reward, dec_s, oracle_s, rows.next_obs)

    def exploration_rows(self, batch: Batch):
        """The rows pi_e's critics train on, paired with b_j and b'_j: the RL rows (pair_rl_with_context_rows,
        MetaCURE's code, section 9.1) or the context sequence's own transitions."""
        return batch.rl if self.cfg.pair_rl_with_context_rows else batch.ctx

    def exploration_target(self, params, target_v_e, belief, post, batch: Batch, hyper):
        """(rows, r_int, y_e): the exploration rows, their intrinsic reward (the predictors at `params`) and the
        stop-gradient Q_e target rs (r + w r_int) + (1 - d) gamma Vbar_e(s', b'_j)."""
        sg = jax.lax.stop_gradient
        rows = self.exploration_rows(batch)
        r_int = sg(self.intrinsic(params, batch.tasks, rows, sg(belief)))
        v_next = self.nets.scalar.apply(target_v_e, jnp.concatenate([rows.next_obs, sg(post)], -1))
        r_e = rows.reward + hyper.intrinsic_weight * r_int
        return rows, r_int, sg(hyper.reward_scale * r_e + (1.0 - rows.terminal) * hyper.gamma * v_next)

    def exploration_q_loss(self, params, rows, belief, y_e, poison=0.0):
        """L_Qe = MSE(Q1_e(s, a, b_j), y_e) + MSE(Q2_e(s, a, b_j), y_e), b_j stop-gradient."""
        sa = jnp.concatenate([rows.obs, rows.action, jax.lax.stop_gradient(belief)], -1)
        q1, q2 = (self.nets.scalar.apply(params[k], sa) for k in ("q1_e", "q2_e"))
        return losses.q_loss(q1, q2, y_e) + poison

    def update(self, state: MetaCureState, hyper, key: jax.Array, poison=0.0):
        """One fused training step, in MetaCURE's update order (SPEC_METACURE section 3).

        poison: added to the `debug_nan_loss` term (NaN injects a fault for tests; 0 otherwise).
        Returns (state, metrics keyed by loss name, and r_int: the batch's mean intrinsic reward).
        """
        cfg = self.cfg
        sg = jax.lax.stop_gradient
        batch = self.sample_batch(state, key)
        poisoned = {n: (poison if n == cfg.debug_nan_loss else 0.0) for n in metacure_loss_names(cfg)}
        params, opt = state.params, dict(state.opt)
        # 0. The context model's own step first (GLOBEX-MetaCURE: vCLUB).
        params, opt, metrics = self.model.pre_step(params, opt, batch, hyper, poisoned)
        # 1-2. Encoder and Q steps from one gradient of (context loss + L_Q) at the pre-step parameters.
        grads, (terms, views) = jax.grad(self.joint_loss, has_aux=True)(params, state.target_v, batch, hyper,
                                                                         poisoned)
        metrics.update(terms)
        groups, g_groups = self.groups(params), self.groups(grads)
        enc_new, opt["encoder"] = adam_step(groups["encoder"], g_groups["encoder"], opt["encoder"], hyper.lr_encoder)
        q_new, opt["q"] = adam_step(groups["q"], g_groups["q"], opt["q"], hyper.lr_q)
        params = dict(params, **q_new)
        rb, belief = batch.rl, sg(views["belief"])
        # 3-5. V, target V and pi on stop-gradient z_j, with the updated Q.
        params, opt, target_v, m = self._actor_step(params, opt, state.target_v, "pi", rb.obs, views["z"],
                                                    batch.key_pi, hyper, poisoned)
        metrics.update(m)
        # 6. The belief-conditioned predictors on stop-gradient b_j.
        d_keys = ("dec_r", "dec_s") if self.dynamics else ("dec_r",)
        dec = {k: params[k] for k in d_keys}

        def dec_loss(dp):
            t = self.predictor_losses(dp, belief, batch, poisoned)
            return sum(t.values()), t

        (_, dec_terms), g_dec = jax.value_and_grad(dec_loss, has_aux=True)(dec)
        dec_new, opt["decoder"] = adam_step(dec, g_dec, opt["decoder"], hyper.lr_decoder)
        params = dict(params, **dec_new)
        metrics.update(dec_terms)
        # 7. The task oracles.
        params, opt, metrics["oracle_r"] = self._oracle_step(params, opt, "oracle_r", batch, rb.reward, hyper,
                                                             poisoned["oracle_r"])
        if self.dynamics:
            params, opt, metrics["oracle_s"] = self._oracle_step(params, opt, "oracle_s", batch, rb.next_obs,
                                                                 hyper, poisoned["oracle_s"])
        # 8-9. b'_j with the updated encoder.
        params = dict(params, **enc_new)
        post = sg(self.model.post_beliefs(params, batch))
        # 10. The intrinsic reward with the updated predictors; pi_e keeps the extrinsic reward too.
        rows, r_int, y_e = self.exploration_target(params, state.target_v_e, belief, post, batch, hyper)
        # 11. Q_e step.
        qe = {k: params[k] for k in ("q1_e", "q2_e")}
        metrics["q_e"], g_qe = jax.value_and_grad(
            lambda qp: self.exploration_q_loss(qp, rows, belief, y_e, poisoned["q_e"]))(qe)
        qe_new, opt["q_e"] = adam_step(qe, g_qe, opt["q_e"], hyper.lr_q)
        params = dict(params, **qe_new)
        # 12-13. V_e, target V_e and pi_e with the updated Q_e, on stop-gradient b_j.
        params, opt, target_v_e, m = self._actor_step(params, opt, state.target_v_e, "pi_e", rows.obs, belief,
                                                      batch.key_pi_e, hyper, poisoned)
        metrics.update(m)
        metrics["r_int"] = jnp.mean(r_int)
        state = state.replace(params=params, opt=opt, target_v=target_v, target_v_e=target_v_e,
                              grad_steps=state.grad_steps + 1)
        return state, metrics

    # ------------------------------------------------------------------ epoch
    def loss_names(self):
        return metacure_loss_names(self.cfg)

    def train(self, state: MetaCureState, hyper, poison=0.0):
        """`grad_steps_per_epoch` fused updates in one lax.scan. Metrics: per-loss mean and first non-finite
        step (-1 if none), and the mean intrinsic reward."""
        key, k_train = jax.random.split(state.key)
        state = state.replace(key=key)
        state, per_step = jax.lax.scan(lambda st, k: self.update(st, hyper, k, poison), state,
                                       jax.random.split(k_train, self.cfg.grad_steps_per_epoch))
        out = {"r_int": jnp.mean(per_step["r_int"])}
        for name in self.loss_names():
            vals = per_step[name]
            bad = ~jnp.isfinite(vals)
            out[f"loss/{name}"] = jnp.mean(vals)
            out[f"nonfinite_step/{name}"] = jnp.where(jnp.any(bad), jnp.argmax(bad), -1)
        return state, out

    def epoch(self, state: MetaCureState, hyper, epoch_idx: jax.Array):
        """One compiled epoch: write the pending collection, train, then one rollout that collects the next
        epoch's rows and, on an evaluation epoch, runs the meta-test. epoch_idx must stay unbatched."""
        state = self.write(state)
        poison = jnp.where(epoch_idx == self.cfg.debug_nan_epoch, jnp.nan, 0.0)
        state, metrics = self.train(state, hyper, poison)
        state, ev = self.rollout(state, epoch_idx)
        metrics.update(ev)
        metrics.update(env_steps=state.env_steps, grad_steps=state.grad_steps, evictions=state.evictions)
        metrics["nonfinite_params"] = jnp.logical_not(
            jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(state.params)])))
        return state, metrics

"""Where a trained point-robot run loses return: exploration or inference. A diagnostic, not a benchmark.

    python -m experiments.probe RUN_DIR [--repeats 5]

Loads RUN_DIR's latest checkpoint and, for every run in it (seed x sweep) and over the held-out test tasks,
prints the adaptation return after five contexts, each followed by the same kind of adaptation episode (SPEC
section 4: deterministic actions, z_g sampled from the posterior of the context, z_l resampled every step):
- `protocol`: the evaluation protocol itself, eval_belief=reset (two exploration episodes with z_g from the
  prior);
- `chain`: the authors' protocol, eval_belief=chain (each test task explores with z_g from the previous test
  task's posterior, in the bank's order);
- `own adaptation`: the task's own first adaptation episode (the protocol's) fed back in as the whole context:
  a context the policy itself produced with a posterior z_g, so in distribution for the encoder;
- `rays`: instead of the policy's exploration, two scripted episodes that head at full speed to two independent
  random points of the unit circle and stop there, which is what posterior-sampled exploration does at its best;
- `no context`: the posterior is the prior (what the policy does knowing nothing).
It also prints how far the protocol's two exploration episodes end from each other and from the origin (two
independent points of the unit circle lie 1.27 apart on average), and the offset and spread across test tasks
of the protocol's posterior means.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

COLUMNS = ("protocol", "chain", "own adaptation", "rays", "no context")


def scripted_episode(env, task, angle, use_next_obs):
    """Context rows of one episode that moves towards angle on the unit circle at full speed, then stays."""
    import jax.numpy as jnp

    from globex_jax.replay import context_vector

    H = env.episode_length
    u = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    k = jnp.arange(1, H + 1, dtype=jnp.float32)
    dist_after = jnp.minimum(0.1 * k, 1.0)
    pos_after = dist_after[:, None] * u
    pos_before = jnp.concatenate([jnp.zeros((1, 2)), pos_after[:-1]])
    moving = (0.1 * k <= 1.0 + 1e-6).astype(jnp.float32)
    action = moving[:, None] * u
    reward = env.reward(pos_after, task.goal)
    return context_vector(env.observe(pos_before, task.goal), action, reward, env.observe(pos_after, task.goal),
                          use_next_obs)


def probe(run_dir: str, repeats: int) -> int:
    import jax
    import jax.numpy as jnp

    from envs.base import take_task
    from envs.point_robot import PointRobot
    from experiments.checkpointed import restore_run
    from globex_jax.distributions import product_of_gaussians
    from globex_jax.replay import transition_context
    from globex_jax.rollout import make_episode_fn

    exp, states, meta = restore_run(run_dir)
    cfg, specs, tr, env = exp.cfg, exp.specs, exp.trainer, exp.env
    if not isinstance(env, PointRobot):
        print(f"error: probe: {cfg.env} is not a point robot", file=sys.stderr)
        return 2
    if cfg.algo not in ("globex", "pearl"):  # the probe asks GLOBEX's agent for its episodes and posteriors
        print(f"error: probe: {run_dir} is a run of {cfg.algo}; the probe reads GLOBEX and PEARL runs",
              file=sys.stderr)
        return 2
    episode = make_episode_fn(tr.agent, deterministic=True, auto_reset=False)
    L = cfg.latent_dim

    def posterior(params, ctx, mask=None):
        return product_of_gaussians(*tr.nets.enc_g.apply(params["enc_g"], ctx), mask=mask)

    def one_task(params, task, adapted, adapted_valid, key):
        k_a, k_own, k_r, k_n = jax.random.split(key, 4)
        angles = jax.random.uniform(k_a, (2,), maxval=2 * jnp.pi)
        rays = jnp.concatenate([scripted_episode(env, task, a, tr.use_next_obs) for a in angles])
        own = transition_context(adapted, tr.use_next_obs)
        return {
            "own adaptation": episode(params, task, k_own, *posterior(params, own, adapted_valid)).episode_return,
            "rays": episode(params, task, k_r, *posterior(params, rays)).episode_return,
            "no context": episode(params, task, k_n, jnp.zeros(L), jnp.ones(L)).episode_return,
        }

    def one_run(state, key):
        n = cfg.num_test_tasks
        tasks = state.test_tasks
        k_eval, k_chain, k_tasks = jax.random.split(key, 3)
        ev = tr.evaluate(state.params, tasks, k_eval)
        chain = tr.evaluate_chained(state.params, tasks, k_chain)
        extra = jax.vmap(lambda i, a, v, k: one_task(state.params, take_task(tasks, i), a, v, k))(
            jnp.arange(n), ev["adapt_transitions"], ev["adapt_valid"], jax.random.split(k_tasks, n))
        ends = ev["explore_position"][:, :, -1, :]  # [task, E, 2]
        return dict(protocol=ev["adapt_return"], chain=chain["adapt_return"], **extra,
                    posterior_mu=ev["adapt_zg_mu"], end_gap=jnp.linalg.norm(ends[:, 0] - ends[:, 1], axis=-1),
                    end_radius=jnp.linalg.norm(ends, axis=-1).mean(-1))

    run = jax.jit(jax.vmap(one_run))
    results = []
    for r in range(repeats):
        keys = jax.random.split(jax.random.PRNGKey(1000 + r), len(specs))
        results.append(jax.device_get(run(states, keys)))
    cat = {k: np.stack([res[k] for res in results]) for k in results[0]}  # [repeat, run, task, ...]

    print(f"{run_dir}: epoch {meta['epoch']}, {cfg.num_test_tasks} test tasks x {repeats} repeats")
    print("| run | " + " | ".join(COLUMNS) + " | exploration end gap | end radius | posterior mean offset / spread |")
    print("|---|" + "---|" * (len(COLUMNS) + 3))
    for i, spec in enumerate(specs):
        mu = cat["posterior_mu"][:, i]  # [repeat, task, L]
        offset = np.linalg.norm(mu.mean(axis=1), axis=-1).mean()
        spread = mu.std(axis=1).mean()
        vals = " | ".join(f"{cat[c][:, i].mean():.2f}" for c in COLUMNS)
        print(f"| {spec.label()} | {vals} | {cat['end_gap'][:, i].mean():.2f} | {cat['end_radius'][:, i].mean():.2f}"
              f" | {offset:.2f} / {spread:.2f} |")
    return 0


def main(argv=None) -> int:
    from globex_jax.config import ConfigError

    p = argparse.ArgumentParser(prog="python -m experiments.probe", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--repeats", type=int, default=5, help="evaluation passes with different keys (default 5)")
    args = p.parse_args(argv)
    if args.repeats < 1:
        print(f"error: repeats: expected a positive count, got {args.repeats}", file=sys.stderr)
        return 2
    try:
        return probe(args.run_dir, args.repeats)
    except ConfigError as e:  # not a run directory, or no usable checkpoint
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

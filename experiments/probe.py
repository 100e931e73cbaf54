"""Where a trained point-robot run loses return: exploration or inference. A diagnostic, not a benchmark.

    python -m experiments.probe RUN_DIR [--repeats 5]

Loads RUN_DIR's latest checkpoint and, for every run in it (seed x sweep) and over the held-out test tasks,
prints the adaptation return under four contexts, each with the same adaptation episode (SPEC section 4:
deterministic actions, z_g from the posterior of the context, z_l resampled every step):
- `protocol`: the evaluation protocol itself (two exploration episodes with z_g from the prior);
- `rays`: instead of the policy's exploration, two scripted episodes that head at full speed to two independent
  random points of the unit circle and stop there, which is what posterior-sampled exploration does at its best;
- `goal rays`: both scripted episodes head to the true goal (the most informative context of that length);
- `no context`: the posterior is the prior (what the policy does knowing nothing).
It also prints how far the protocol's two exploration episodes end from each other and from the origin (two
independent points of the unit circle lie 1.27 apart on average), and the offset and spread across test tasks
of the posterior means.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def scripted_episode(env, task, angle, use_next_obs):
    """Transitions of one episode that moves towards angle on the unit circle at full speed, then stays."""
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
    return context_vector(pos_before, action, reward, pos_after, use_next_obs)


def probe(run_dir: str, repeats: int) -> int:
    import jax
    import jax.numpy as jnp

    from envs.base import take_task
    from envs.point_robot import PointRobot
    from experiments.train import load_run
    from globex_jax.checkpoint import Checkpoints
    from globex_jax.distributions import product_of_gaussians
    from globex_jax.rollout import make_episode_fn
    from globex_jax.run import Experiment

    cfg, _, specs = load_run(run_dir)
    exp = Experiment(cfg, specs)
    if not isinstance(exp.env, PointRobot):
        print(f"error: probe: {cfg.env} is not a point robot", file=sys.stderr)
        return 2
    record = dict(config=cfg.to_dict(), runs=[s.as_dict() for s in specs])
    ckpt = Checkpoints(run_dir, cfg.max_to_keep)
    try:
        states, meta = ckpt.restore_latest(exp.abstract_state, record)
    finally:
        ckpt.close()
    tr, env = exp.trainer, exp.env
    episode = make_episode_fn(tr.agent, deterministic=True, auto_reset=False)
    L = cfg.latent_dim

    def posterior(params, ctx):
        return product_of_gaussians(*tr.nets.enc_g.apply(params["enc_g"], ctx))

    def one_task(params, task, key):
        _, k_a, _, k_r, k_g, k_n = jax.random.split(key, 6)
        angles = jax.random.uniform(k_a, (2,), maxval=2 * jnp.pi)
        rays = jnp.concatenate([scripted_episode(env, task, a, tr.use_next_obs) for a in angles])
        goal_angle = jnp.arctan2(task.goal[1], task.goal[0])
        goal_rays = jnp.concatenate([scripted_episode(env, task, goal_angle, tr.use_next_obs)] * 2)
        out = {}
        for name, ctx, k in (("rays", rays, k_r), ("goal rays", goal_rays, k_g)):
            out[name] = episode(params, task, k, *posterior(params, ctx)).episode_return
        out["no context"] = episode(params, task, k_n, jnp.zeros(L), jnp.ones(L)).episode_return
        return out

    def one_run(state, key):
        n = cfg.num_test_tasks
        tasks = state.test_tasks
        keys = jax.random.split(key, n)
        ev = tr.evaluate(state.params, tasks, key)
        extra = jax.vmap(lambda i, k: one_task(state.params, take_task(tasks, i), k))(jnp.arange(n), keys)
        ends = ev["explore_position"][:, :, -1, :]  # [task, E, 2]
        return dict(protocol=ev["adapt_return"], **extra, posterior_mu=ev["adapt_zg_mu"],
                    end_gap=jnp.linalg.norm(ends[:, 0] - ends[:, 1], axis=-1),
                    end_radius=jnp.linalg.norm(ends, axis=-1).mean(-1))

    run = jax.jit(jax.vmap(one_run))
    results = []
    for r in range(repeats):
        keys = jax.random.split(jax.random.PRNGKey(1000 + r), len(specs))
        results.append(jax.device_get(run(states, keys)))
    cat = {k: np.stack([res[k] for res in results]) for k in results[0]}  # [repeat, run, task, ...]

    print(f"{run_dir}: epoch {meta['epoch']}, {cfg.num_test_tasks} test tasks x {repeats} repeats")
    cols = ("protocol", "rays", "goal rays", "no context")
    print("| run | " + " | ".join(cols) + " | exploration end gap | end radius | posterior mean offset / spread |")
    print("|---|" + "---|" * (len(cols) + 3))
    for i, spec in enumerate(specs):
        mu = cat["posterior_mu"][:, i]  # [repeat, task, L]
        offset = np.linalg.norm(mu.mean(axis=1), axis=-1).mean()
        spread = mu.std(axis=1).mean()
        vals = " | ".join(f"{cat[c][:, i].mean():.2f}" for c in cols)
        print(f"| {spec.label()} | {vals} | {cat['end_gap'][:, i].mean():.2f} | {cat['end_radius'][:, i].mean():.2f}"
              f" | {offset:.2f} / {spread:.2f} |")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.probe", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--repeats", type=int, default=5, help="evaluation passes with different keys (default 5)")
    args = p.parse_args(argv)
    if args.repeats < 1:
        print(f"error: repeats: expected a positive count, got {args.repeats}", file=sys.stderr)
        return 2
    return probe(args.run_dir, args.repeats)


if __name__ == "__main__":
    sys.exit(main())

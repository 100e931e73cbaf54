"""Evaluate a run's latest checkpoint with the meta-test protocol on N tasks, and write JSON.

    python -m experiments.evaluate RUN_DIR --tasks test|train|ood [--num-tasks N] [--seed K] [--embeddings]
        [--out FILE]

- `test`: N fresh tasks of the training distribution (not the run's own test tasks);
- `train`: the run's first N training tasks;
- `ood`: N tasks from outside the training distribution (the env's `ood_range`, README "Out-of-distribution
  tasks"); envs without one (cheetah-dir, ant-dir, humanoid-dir) are refused.
Fresh tasks are drawn with fold_in(PRNGKey(K), run seed), so every algorithm's run of one seed meets the same
tasks and the comparison pairs by seed. Each run is evaluated with the reset protocol (SPEC section 4) and, for
an eval_belief=chain run, the chained one too (`*_chain` keys).

Writes RUN_DIR/eval-test.json, RUN_DIR/eval-train.json or RUN_DIR/ood.json (the file `experiments.report` reads
for its OOD column), unless --out names another. With --embeddings it also writes RUN_DIR/embeddings.npz, the
inputs of Fig. 4: per run and task the adapted global posterior mean, the task parameter, and along the
adaptation episode the local embedding's mean at each step beside the distance to the goal (point robots) or the
velocity error (cheetah-vel tasks). It runs where the checkpoint is.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from globex_jax.config import ConfigError

DEFAULT_FILES = {"test": "eval-test.json", "train": "eval-train.json", "ood": "ood.json"}


def task_parameter(env, tasks) -> tuple[str, np.ndarray] | None:
    """The scalar that names a task, for colouring Fig. 4: goal angle, target velocity or direction."""
    if hasattr(tasks, "goal"):
        goal = np.asarray(tasks.goal)
        return "goal angle", np.mod(np.arctan2(goal[:, 1], goal[:, 0]), 2 * np.pi)
    if hasattr(tasks, "velocity"):
        return "target velocity", np.asarray(tasks.velocity)
    if hasattr(tasks, "direction"):
        return "direction", np.asarray(tasks.direction)
    if hasattr(tasks, "angle"):  # ant-dir, humanoid-dir
        return "direction angle", np.mod(np.asarray(tasks.angle), 2 * np.pi)
    return None


def local_signal(env, tasks, results) -> tuple[str, np.ndarray] | None:
    """What the local embedding should track along the adaptation episode [T, H]."""
    from envs.point_robot import PointRobot

    tr = results["adapt_transitions"]
    if isinstance(env, PointRobot):
        pos = np.asarray(results["adapt_position"])  # after each move
        return "distance to the goal", np.linalg.norm(pos - np.asarray(tasks.goal)[:, None], axis=-1)
    if hasattr(tasks, "velocity") and hasattr(env, "ctrl_cost"):
        # reward = -|v_x - v| - ctrl_cost ||a||^2 (dense cheetah-vel); the sparse variant has no such identity
        if env.name == "cheetah-vel":
            a2 = np.sum(np.asarray(tr.action) ** 2, axis=-1)
            return "velocity error", -(np.asarray(tr.reward) + env.ctrl_cost * a2)
    return None


def make_tasks(exp, states, r: int, kind: str, n: int, seed: int):
    import jax

    from envs.base import num_tasks, take_task

    env, spec = exp.env, exp.specs[r]
    if kind == "train":
        bank = jax.tree.map(lambda x: x[r], states.train_tasks)
        have = num_tasks(bank)
        if n > have:
            raise ConfigError(f"num-tasks: the run has {have} training tasks, {n} asked for")
        return take_task(bank, np.arange(n))
    key = jax.random.fold_in(jax.random.PRNGKey(seed), spec.seed)
    if kind == "test":
        return env.sample_tasks(key, n)
    try:
        return env.sample_ood_tasks(key, n)
    except NotImplementedError:
        raise ConfigError(f"tasks: {env.name} has no out-of-distribution range (README: \"Out-of-distribution "
                          "tasks\")") from None


def evaluate_run_dir(run_dir: str, kind: str, n: int, seed: int, embeddings: bool) -> tuple[dict, dict | None]:
    """(the JSON record, the Fig. 4 arrays or None) of every run in run_dir's latest checkpoint."""
    import jax

    from envs.base import compiler_options
    from experiments.checkpointed import restore_run
    from globex_jax.evaluate import summarize
    from globex_jax.networks import gru_head

    exp, states, meta = restore_run(run_dir)
    cfg, trainer, env = exp.cfg, exp.trainer, exp.env
    opts = compiler_options(env) or None
    evaluate = jax.jit(trainer.evaluate, compiler_options=opts)
    chained = jax.jit(trainer.evaluate_chained, compiler_options=opts) if cfg.eval_belief == "chain" else None
    runs, arrays = [], {"zg_mu": [], "zl_mu": [], "param": [], "signal": []}
    names = {}
    for r, spec in enumerate(exp.specs):
        params = jax.tree.map(lambda x: x[r], states.params)
        tasks = make_tasks(exp, states, r, kind, n, seed)
        key = jax.random.fold_in(jax.random.PRNGKey(seed + 1), spec.seed)
        results = jax.device_get(evaluate(params, tasks, key))
        row = dict(spec.as_dict(), **{k: float(v) for k, v in summarize(results).items()})
        if chained is not None:
            row.update({k: float(v) for k, v in summarize(chained(params, tasks, key), "_chain").items()})
        runs.append(row)
        if embeddings:
            param, signal = task_parameter(env, tasks), local_signal(env, tasks, results)
            arrays["zg_mu"].append(np.asarray(results["adapt_zg_mu"]))
            if trainer.globex:  # the mean of the q_l that step t's z_l was drawn from
                tr = results["adapt_transitions"]
                if trainer.agent.gru:  # the head of the GRU state before step t
                    mu_l = gru_head(trainer.nets.enc_l, params["enc_l"], tr.prev_hidden)[0]
                else:  # q_l(. | c_{t-1})
                    mu_l = trainer.nets.enc_l.apply(params["enc_l"], tr.prev_context)[0]
                arrays["zl_mu"].append(np.asarray(mu_l))
            if param is not None:
                names["param"] = param[0]
                arrays["param"].append(param[1])
            if signal is not None:
                names["signal"] = signal[0]
                arrays["signal"].append(signal[1])
    record = dict(run_dir=run_dir, env=cfg.env, algo=cfg.algo, epoch=meta["epoch"], tasks=kind, num_tasks=n,
                  seed=seed, task_range=env.ood_range if kind == "ood" else kind, eval_belief=cfg.eval_belief,
                  runs=runs)
    fig4 = None
    if embeddings:
        fig4 = {k: np.stack(v) for k, v in arrays.items() if v}
        fig4.update({f"{k}_name": np.asarray(v) for k, v in names.items()})
        fig4["runs"] = np.asarray([json.dumps(s.as_dict()) for s in exp.specs])
    return record, fig4


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("--tasks", choices=("test", "train", "ood"), default="test")
    p.add_argument("--num-tasks", dest="num_tasks", type=int, default=None,
                   help="tasks per run (default: the run's num_test_tasks)")
    p.add_argument("--seed", type=int, default=0, help="key of the fresh tasks and of the episodes (default 0)")
    p.add_argument("--embeddings", action="store_true", help="also write embeddings.npz (Fig. 4's inputs)")
    p.add_argument("--out", default=None, help="the JSON file (default: in RUN_DIR, by --tasks)")
    args = p.parse_args(argv)
    try:
        if not os.path.isdir(args.run_dir):
            raise ConfigError(f"run_dir: {args.run_dir} is not a directory")
        if args.num_tasks is not None and args.num_tasks <= 0:
            raise ConfigError(f"num-tasks: must be positive, got {args.num_tasks}")
        if not 0 <= args.seed < 2**31:
            raise ConfigError(f"seed: expected an integer in [0, 2**31), got {args.seed}")
        from experiments.train import load_run

        n = args.num_tasks or load_run(args.run_dir)[0].num_test_tasks
        record, fig4 = evaluate_run_dir(args.run_dir, args.tasks, n, args.seed, args.embeddings)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = args.out or os.path.join(args.run_dir, DEFAULT_FILES[args.tasks])
    with open(out + ".tmp", "w") as f:
        json.dump(record, f, indent=2)
    os.replace(out + ".tmp", out)
    if fig4 is not None:
        np.savez(os.path.join(args.run_dir, "embeddings.npz"), **fig4)
    cells = ", ".join(f"{r['seed']}: {r['adapt_return']:.2f}" for r in record["runs"])
    print(f"{args.run_dir}: epoch {record['epoch']}, {n} {args.tasks} tasks, adapt_return by seed {cells}; "
          f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

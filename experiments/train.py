"""Train GLOBEX or PEARL on a meta-task environment.

    python -m experiments.train --env point-robot --algo globex --seeds 0 --epochs N --out runs/NAME \
        [--preset paper|cpu|tiny] [--set field=value ...] [--sweep field=v1,v2 ...]

Seeds and sweep values run as one vmapped program. Writes config.json,
metrics.jsonl, metrics.csv, TensorBoard events, summary.json and PNG plots to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from importlib import metadata

from globex_jax.config import PRESETS, ConfigError, coerce_value, make_config


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="point-robot", help="environment name (see envs/registry.py)")
    p.add_argument("--algo", default="globex", help="globex or pearl")
    p.add_argument("--preset", default="paper", help=f"one of {', '.join(PRESETS)}")
    p.add_argument("--seeds", default="0", help="comma-separated seeds, run as one vmapped program")
    p.add_argument("--epochs", type=str, default=None, help="number of epochs (overrides the preset)")
    p.add_argument("--out", default=None, help="run directory")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field (SPEC section 7 names); repeatable")
    p.add_argument("--sweep", dest="sweeps", action="append", default=[], metavar="FIELD=V1,V2",
                   help="vmap over values of a traced field, crossed with the seeds; repeatable")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no results table")
    return p


class UsageError(Exception):
    pass


def parse_overrides(sets: list[str], epochs: str | None) -> dict:
    out = {}
    for item in sets:
        if "=" not in item:
            raise ConfigError(f"--set: expected field=value, got {item!r}")
        k, _, v = item.partition("=")
        k = k.strip()
        if k in ("env", "algo"):
            raise ConfigError(f"--set: use --{k} to choose the {k}")
        out[k] = coerce_value(k, v.strip())
    if epochs is not None:
        out["epochs"] = coerce_value("epochs", epochs)
    return out


def versions() -> dict:
    vs = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "flax", "optax", "distrax", "chex", "orbax-checkpoint", "mujoco", "mujoco-mjx", "brax"):
        try:
            vs[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vs[pkg] = None
    return vs


def prepare_out_dir(out: str, overwrite: bool) -> None:
    if os.path.exists(out) and os.listdir(out):
        if not overwrite:
            raise ConfigError(f"out: {out} already exists; pass --overwrite to replace it")
        shutil.rmtree(out)
    os.makedirs(out, exist_ok=True)


def results_table(summary: dict) -> str:
    swept = summary["swept_fields"]
    head = ["seed"] + swept + ["final adapt_return", "last-10 mean", "env steps", "epochs"]
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for r in summary["runs"]:
        cells = [str(r["seed"])] + [f"{r[k]:g}" for k in swept]
        cells += [f"{r['final_adapt_return']:.2f}", f"{r['final_performance']:.2f}", str(r["env_steps"]),
                  str(r["epochs"])]
        lines.append(" | ".join(cells))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return train(args, argv if argv is not None else sys.argv[1:])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def train(args, argv) -> int:
    from envs.registry import make_env
    from globex_jax.run import Experiment, NonFiniteError, make_specs, parse_seeds, parse_sweep

    if args.out is None:
        raise ConfigError("out: --out DIR is required")
    try:
        env = make_env(args.env)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    overrides = parse_overrides(args.sets, args.epochs)
    cfg = make_config(args.env, args.algo, args.preset, overrides, episode_length=env.episode_length)
    specs = make_specs(parse_seeds(args.seeds), parse_sweep(args.sweeps))
    exp = Experiment(cfg, specs, env)  # validates before anything compiles
    prepare_out_dir(args.out, args.overwrite)
    swept = [k for k, _ in specs[0].swept]

    import jax
    from tqdm import tqdm

    from experiments import plots
    from globex_jax.logging import MetricsLog

    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(dict(config=cfg.to_dict(), preset=args.preset, seeds=[s.seed for s in specs[: len(set(
            s.seed for s in specs))]], sweep={k: sorted({dict(s.swept)[k] for s in specs}) for k in swept},
            runs=[s.as_dict() for s in specs], command=["python", "-m", "experiments.train", *argv],
            versions=versions(), device=str(jax.devices()[0].device_kind)), f, indent=2)

    t_start = time.perf_counter()
    states = exp.init_state()
    jax.block_until_ready(states)
    init_s = time.perf_counter() - t_start
    compile_s = exp.compile(states)
    log = MetricsLog(args.out)
    bar = tqdm(total=cfg.epochs, desc=f"{cfg.algo}/{cfg.env}", disable=args.quiet, unit="epoch")
    epoch_times = []
    rows_all = []
    t_loop = time.perf_counter()
    try:
        for e in range(cfg.epochs):
            t0 = time.perf_counter()
            states, metrics = exp.epoch(states, e)
            epoch_times.append(time.perf_counter() - t0)
            exp.check_finite(metrics, e)
            rows = exp.rows(metrics, e, time.perf_counter() - t_start)
            log.write(rows)
            rows_all.extend(rows)
            bar.update(1)
            if rows:
                bar.set_postfix(env_steps=rows[0]["env_steps"], adapt_return=f"{rows[0]['adapt_return']:.2f}")
    except NonFiniteError as err:
        bar.close()
        log.close()
        print(f"error: {err}", file=sys.stderr)
        return 3
    bar.close()
    log.close()

    traj = None
    if env.name in ("point-robot", "sparse-point-robot"):
        traj = exp.trajectories(states)
    plot_paths = plots.write_plots(args.out, rows_all, swept, env.name, cfg.algo, traj)

    runs = []
    for r, spec in enumerate(specs):
        mine = [row for row in rows_all if row["seed"] == spec.seed
                and all(row[k] == v for k, v in spec.swept)]
        last10 = [row["adapt_return"] for row in mine[-10:]]
        runs.append(dict(spec.as_dict(), final_adapt_return=mine[-1]["adapt_return"],
                         final_performance=sum(last10) / len(last10), env_steps=mine[-1]["env_steps"],
                         epochs=mine[-1]["epoch"], evictions=mine[-1]["evictions"]))
    steady = epoch_times[1:] or epoch_times
    summary = dict(
        env=cfg.env, algo=cfg.algo, preset=args.preset, swept_fields=swept, runs=runs,
        init_s=round(init_s, 2), compile_s=round(compile_s, 2),
        epoch_s=round(sum(steady) / len(steady), 3), train_loop_s=round(time.perf_counter() - t_loop, 2),
        wall_s=round(time.perf_counter() - t_start, 2), plots=[os.path.basename(p) for p in plot_paths],
    )
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if not args.quiet:
        print(results_table(summary))
        print(f"compile {compile_s:.1f} s, {summary['epoch_s']:.2f} s/epoch, wall {summary['wall_s']:.0f} s; "
              f"outputs in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

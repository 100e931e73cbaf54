"""Train GLOBEX, PEARL, MetaCURE or GLOBEX-MetaCURE on a meta-task environment.

    python -m experiments.train --env point-robot --algo globex --seeds 0 --out runs/NAME
        [--preset paper|cpu|tiny] [--epochs N] [--set field=value ...] [--sweep field=v1,v2 ...]
        [--devices N|all]
    python -m experiments.train --resume runs/NAME [--devices N|all]
    python -m experiments.train --config runs/NAME/config.json --out runs/AGAIN [--set ...]
    python -m experiments.train --list-fields [--env ENV] [--algo ALGO]

Seeds and sweep values run as one vmapped program; --devices shards those runs over local devices
(the run count must divide over them). Writes config.json, checkpoints/, metrics.jsonl,
metrics.csv, TensorBoard events, summary.json and PNG plots to --out. SIGINT or SIGTERM stops the run
after the epoch in flight, with a checkpoint that --resume continues from.

Exit status: 0 finished (or stopped by --stop-after); 2 bad input or an unusable checkpoint; 3 a non-finite
loss or parameter; 128 + the signal's number when stopped by SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import signal
import sys
import time
from importlib import metadata

from envs.point_robot import PointRobot
from globex_jax.config import PRESETS, Config, ConfigError, coerce_value, make_config

# Used when a flag is not given; kept apart from argparse so that --resume can tell a given flag from a default.
DEFAULTS = dict(env="point-robot", algo="globex", preset="paper", seeds="0")


def build_parser() -> argparse.ArgumentParser:
    from envs.registry import env_names
    from globex_jax.config import ALGOS

    p = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", help=f"environment, one of: {', '.join(env_names())}; default {DEFAULTS['env']}")
    p.add_argument("--algo", help=f"algorithm, one of: {', '.join(ALGOS)}; default {DEFAULTS['algo']}")
    p.add_argument("--preset", help=f"preset, one of: {', '.join(PRESETS)}; default {DEFAULTS['preset']}")
    p.add_argument("--seeds", help=f"comma-separated seeds in [0, 2**32), run as one vmapped program; default "
                                   f"{DEFAULTS['seeds']}")
    p.add_argument("--epochs", type=str, default=None, help="number of epochs (overrides the preset)")
    p.add_argument("--devices", default=None, metavar="N|all",
                   help="shard the runs (seeds x sweep values) over N local devices, or all of them, in one "
                        "compiled program; the number of runs must divide by N (refused otherwise, before "
                        "compiling; no padding). Not part of the config: a --resume may use another count. "
                        "Default 1")
    p.add_argument("--out", default=None, help="run directory")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field (--list-fields names them); repeatable")
    p.add_argument("--sweep", dest="sweeps", action="append", default=[], metavar="FIELD=V1,V2",
                   help="vmap over values of a traced field, crossed with the seeds; repeatable")
    p.add_argument("--config", dest="config_file", metavar="FILE", default=None,
                   help="start from a run's saved config.json (its config, seeds and sweep); --set, --seeds and "
                        "--sweep override it")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="continue the run in DIR from its latest checkpoint, with its saved config")
    p.add_argument("--stop-after", dest="stop_after", metavar="EPOCH", default=None,
                   help="checkpoint and stop after this epoch (for jobs with a time limit); --resume continues")
    p.add_argument("--list-fields", dest="list_fields", action="store_true",
                   help="print every config field (meaning, traced or static, each preset's value) and exit")
    p.add_argument("--print-config", dest="print_config", action="store_true",
                   help="print the resolved config, seeds and sweep of the given flags and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no results table")
    p.add_argument("--compile-after-init", dest="compile_after_init", action="store_true",
                   help="compile the epoch after init, not alongside it in a second thread (to time each alone)")
    p.add_argument("--checkpoint-staging", dest="checkpoint_staging", choices=("host", "device", "auto"),
                   default="host",
                   help="how a checkpoint leaves the device before the next epoch runs: host (copied to host "
                        "memory first; the default), device (copied on the device, moved to host memory while "
                        "the next epoch runs; needs the state's size in free device memory) or auto (device "
                        "where it fits, else host). The same checkpoints and results either way")
    p.add_argument("--compile-cache", dest="compile_cache", metavar="DIR", default=None,
                   help="JAX's persistent compilation cache, so that a rerun or a resume of the same program "
                        f"skips compiling; default $JAX_COMPILATION_CACHE_DIR, else {DEFAULT_CACHE}")
    p.add_argument("--no-compile-cache", dest="no_compile_cache", action="store_true",
                   help="compile everything afresh and cache nothing")
    return p


DEFAULT_CACHE = "~/.cache/globex-jax/xla"


def configure_compile_cache(args) -> str | None:
    """Point JAX's persistent compilation cache at its directory, before anything compiles (JAX
    decides at its first compile whether a cache is in use). Returns the directory, or None."""
    import jax

    if args.no_compile_cache:
        if args.compile_cache is not None:
            raise ConfigError("compile-cache: --compile-cache DIR and --no-compile-cache contradict; pass one")
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.path.expanduser(args.compile_cache or os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_CACHE)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def parse_overrides(sets: list[str], epochs: str | None) -> dict:
    out = {}
    for item in sets:
        if "=" not in item:
            raise ConfigError(f"--set: expected field=value, got {item!r}")
        k, _, v = item.partition("=")
        k = k.strip()
        if k in ("env", "algo"):
            raise ConfigError(f"--set: use --{k} to choose the {k}")
        if not v.strip():
            raise ConfigError(f"--set: {k} needs a value, got {item!r}")
        out[k] = coerce_value(k, v.strip())  # a field set twice takes the last value, as flags usually do
    if epochs is not None:
        out["epochs"] = coerce_value("epochs", epochs)
    return out


def parse_stop_after(text: str | None) -> int | None:
    if text is None:
        return None
    try:
        epoch = int(text)
    except ValueError:
        raise ConfigError(f"stop-after: expected a positive epoch number, got {text!r}") from None
    if epoch <= 0:
        raise ConfigError(f"stop-after: expected a positive epoch number, got {text!r}")
    return epoch


def versions() -> dict:
    vs = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "flax", "optax", "distrax", "chex", "orbax-checkpoint", "mujoco", "mujoco-core",
                "mujoco-mjx", "brax"):
        try:
            vs[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            vs[pkg] = None
    return vs


def git_record() -> dict:
    """The checkout's commit and whether tracked files differ from it; nulls outside a git checkout; and
    GLOBEX_SOURCE_COMMIT as `source_commit` where it is set."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*cmd: str) -> str | None:
        try:
            proc = subprocess.run(["git", "-C", root, *cmd], capture_output=True, text=True, timeout=20)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return proc.stdout if proc.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    record = dict(commit=commit.strip() if commit else None,
                  dirty=bool(status.strip()) if status is not None else None)
    # a copy whose git metadata is not its own names the commit it was made from (scripts/gpu_stamp.sh)
    source = os.environ.get("GLOBEX_SOURCE_COMMIT", "").strip()
    return dict(record, source_commit=source) if source else record


def load_run(run_dir: str):
    """The saved config, preset and runs of `run_dir`, for --resume."""
    return _load_run(run_dir)[:3]


def _load_run(run_dir: str):
    if not os.path.isdir(run_dir):
        raise ConfigError(f"resume: {run_dir} is not a directory")
    return load_saved_config(os.path.join(run_dir, "config.json"), "resume",
                             "--resume needs a run directory written by this program")


def load_saved_config(path: str, flag: str, missing_hint: str):
    """(config, preset, runs) of a config.json written by this program; ConfigError naming `flag` if unusable."""
    from globex_jax.run import RunSpec

    try:
        with open(path) as f:
            saved = json.load(f)
        cfg = Config.from_dict(saved["config"])
        specs = [RunSpec(int(r["seed"]), tuple((k, float(v)) for k, v in r.items() if k != "seed"))
                 for r in saved["runs"]]
        preset = saved["preset"]
        sweep = {str(k): [float(x) for x in v] for k, v in saved.get("sweep", {}).items()}
    except FileNotFoundError:
        raise ConfigError(f"{flag}: {path} not found; {missing_hint}") from None
    except IsADirectoryError:
        raise ConfigError(f"{flag}: {path} is a directory; {missing_hint}") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{flag}: {path} is not valid JSON ({e})") from None
    except ConfigError as e:
        raise ConfigError(f"{flag}: {path}: {e}") from None
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ConfigError(f"{flag}: {path} is damaged ({type(e).__name__}: {e})") from None
    return cfg, preset, specs, sweep


def refuse_conflicts(args, run_dir: str, cfg: Config, preset: str, specs, saved_sweep: dict) -> None:
    """A resumed run keeps its saved config: a flag that would change it is refused, naming the field."""
    from globex_jax.run import parse_seeds, parse_sweep

    def conflict(field: str, given: str, saved) -> None:
        raise ConfigError(f"{field}: {given} conflicts with the saved config of {run_dir} ({field}={saved!r}); "
                          "a resumed run keeps its config")

    if args.overwrite:
        raise ConfigError("overwrite: --resume continues a run and --overwrite replaces it; pass only one")
    if args.out is not None and os.path.abspath(args.out) != os.path.abspath(run_dir):
        conflict("out", f"--out {args.out}", run_dir)
    for field in ("env", "algo"):
        given = getattr(args, field)
        if given is not None and given != getattr(cfg, field):
            conflict(field, f"--{field} {given}", getattr(cfg, field))
    if args.preset is not None and args.preset != preset:
        conflict("preset", f"--preset {args.preset}", preset)
    saved_seeds = sorted({s.seed for s in specs})
    if args.seeds is not None and sorted(parse_seeds(args.seeds)) != saved_seeds:
        conflict("seeds", f"--seeds {args.seeds}", saved_seeds)
    if args.sweeps and ({k: sorted(v) for k, v in parse_sweep(args.sweeps).items()}
                        != {k: sorted(v) for k, v in saved_sweep.items()}):
        conflict("sweep", " ".join(f"--sweep {s}" for s in args.sweeps), saved_sweep)
    for field, value in parse_overrides(args.sets, args.epochs).items():
        if value != getattr(cfg, field):
            flag = f"--epochs {args.epochs}" if field == "epochs" and args.epochs is not None else f"--set {field}"
            conflict(field, flag, getattr(cfg, field))


class StopSignal:
    """SIGINT and SIGTERM ask the loop to stop after the epoch in flight.

    The compiled epoch donates its state, so there is nothing to save until it returns. The first signal
    restores the previous handlers, so a second one acts at once; the checkpoints on disk stay complete.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._previous = {}

    def __enter__(self) -> StopSignal:
        self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def _handle(self, signum, frame) -> None:
        self.signum = signum
        self._restore()
        print(f"{signal.Signals(signum).name}: stopping after the epoch in flight; send it again to stop now",
              file=sys.stderr)

    def _restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def __exit__(self, *exc) -> None:
        self._restore()


def progress_returns(returns: list[float]) -> str:
    """The progress bar's adapt_return: the value of one run; the mean and [min, max] of several."""
    if len(returns) == 1:
        return f"{returns[0]:.2f}"
    return f"mean {sum(returns) / len(returns):.2f} [{min(returns):.2f}, {max(returns):.2f}]"


def results_table(summary: dict) -> str:
    swept = summary["swept_fields"]
    head = ["seed"] + swept + [f"final adapt_return ({summary['eval_belief']})", "last-10 mean", "env steps",
                               "epochs"]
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
        if args.list_fields:
            return list_fields(args)
        configure_compile_cache(args)
        return train(args, argv if argv is not None else sys.argv[1:])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # outside the epoch loop (compiling, plotting): the checkpoints are complete
        print("interrupted", file=sys.stderr)
        return 128 + signal.SIGINT
    except Exception as e:  # noqa: BLE001 - only the device running out of memory is turned into a line
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        first = str(e).strip().splitlines()[0][:300]
        print(f"error: memory: the device ran out of memory ({first}); shrink the schedule, the task counts or "
              "the number of runs", file=sys.stderr)
        return 2


def list_fields(args) -> int:
    from globex_jax.config import ALGOS, field_table

    env = _make_env(args.env or DEFAULTS["env"])
    algo = args.algo or DEFAULTS["algo"]
    if algo not in ALGOS:
        raise ConfigError(f"algo: unknown algorithm {algo!r}; allowed: {', '.join(ALGOS)}")
    print(field_table(env.name, algo, env.episode_length))
    return 0


def _make_env(name: str, newton_loop: str = "while"):
    import contextlib

    from envs.registry import make_env

    try:
        # mujoco.mjx prints its optional backends' import failures ("Failed to import warp") to stdout, which
        # --print-config and --list-fields keep for their output.
        with contextlib.redirect_stdout(sys.stderr):
            return make_env(name, newton_loop)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def check_sweep(cfg: Config, overrides: dict, sweep: dict) -> None:
    """Refuse sweeps that would silently do nothing; warn of --set fields the algorithm never reads."""
    from globex_jax.config import UNUSED_BY_ALGO

    from globex_jax.run import sweep_fields

    both = [k for k in sweep_fields(sweep) if k in overrides]
    if both:
        raise ConfigError(f"sweep: {both[0]} is given by both --set and --sweep; pass one")
    unused = UNUSED_BY_ALGO.get(cfg.algo, ())
    for k in sweep_fields(sweep):
        if k in unused:
            raise ConfigError(f"sweep: --algo {cfg.algo} does not use {k}, so its runs would be identical")
    for k in overrides:
        if k in unused:
            print(f"warning: --algo {cfg.algo} does not use {k}; --set {k} has no effect", file=sys.stderr)


def setup(args):
    """Everything from the flags (or the saved run) to a validated Experiment; writes nothing."""
    from globex_jax.run import Experiment, make_specs, parse_seeds, parse_sweep

    seeds_text = DEFAULTS["seeds"] if args.seeds is None else args.seeds
    if args.resume is not None:
        if args.config_file is not None:
            raise ConfigError("config: --resume continues a run with its own config; drop --config")
        out = args.resume
        cfg, preset, specs, sweep = _load_run(out)
        refuse_conflicts(args, out, cfg, preset, specs, sweep)
        env = _make_env(cfg.env)
    else:
        if args.out is None and not args.print_config:
            raise ConfigError("out: --out DIR is required")
        out = args.out
        overrides = parse_overrides(args.sets, args.epochs)
        sweep = parse_sweep(args.sweeps)
        if args.config_file is not None:
            for flag in ("env", "algo", "preset"):
                if getattr(args, flag) is not None:
                    raise ConfigError(f"config: --{flag} cannot be combined with --config, whose file gives it")
            cfg, preset, saved, saved_sweep = load_saved_config(
                args.config_file, "config", "--config needs a config.json written by this program")
            env = _make_env(cfg.env)
            cfg = cfg.replace(**overrides)
            if args.seeds is None and not args.sweeps:
                specs, sweep = saved, saved_sweep
            else:
                seeds = (parse_seeds(seeds_text) if args.seeds is not None
                         else list(dict.fromkeys(s.seed for s in saved)))
                sweep = sweep or saved_sweep
                specs = make_specs(seeds, sweep)
        else:
            preset = args.preset or DEFAULTS["preset"]
            env = _make_env(args.env or DEFAULTS["env"])
            cfg = make_config(env.name, args.algo or DEFAULTS["algo"], preset, overrides,
                              episode_length=env.episode_length)
            specs = make_specs(parse_seeds(seeds_text), sweep)
        check_sweep(cfg, overrides, sweep)
    if cfg.newton_loop != "while":  # the env was built before the config named its Newton loop
        env = _make_env(cfg.env, cfg.newton_loop)
    from globex_jax.run import resolve_devices

    devices = resolve_devices(args.devices)
    # The Experiment validates (the config, then the runs over the devices) before anything compiles.
    return Experiment(cfg, specs, env, sweep, devices=devices), out, preset


def run_record(exp, preset: str, argv) -> dict:
    """config.json: the config, runs, seeds and sweep, and what it ran with (command, versions, git, device and
    the number of devices the first process sharded the runs over; a resume may use another), and the process's
    XLA_FLAGS (they change the compiled program's speed, not what it computes)."""
    import jax

    specs = exp.specs
    return dict(config=exp.cfg.to_dict(), runs=[s.as_dict() for s in specs], preset=preset,
                seeds=list(dict.fromkeys(s.seed for s in specs)), sweep=exp.sweep,
                command=["python", "-m", "experiments.train", *argv], versions=versions(), git=git_record(),
                device=str(jax.devices()[0].device_kind), devices=exp.devices,
                xla_flags=os.environ.get("XLA_FLAGS", ""))


def train(args, argv) -> int:
    from globex_jax.rundir import RunDirLock, check_writable, contents

    exp, out, preset = setup(args)
    cfg, specs = exp.cfg, exp.specs
    stop_after = parse_stop_after(args.stop_after)
    if stop_after is not None and stop_after > cfg.epochs:
        raise ConfigError(f"stop-after: epoch {stop_after} is beyond the run's {cfg.epochs} epochs")
    if args.print_config:
        print(json.dumps(run_record(exp, preset, argv), indent=2))
        return 0
    fresh = args.resume is None
    if fresh:
        check_writable(out)
        if contents(out) and not args.overwrite:
            raise ConfigError(f"out: {out} already exists; pass --resume {out} to continue it or --overwrite "
                              "to replace it")
    exp.check_memory()  # traced from the state's shapes: nothing is compiled or written yet
    record = dict(config=cfg.to_dict(), runs=[s.as_dict() for s in specs])

    from globex_jax.checkpoint import Checkpoints

    with RunDirLock(out).acquire(create=fresh) as lock:
        if fresh:
            lock.clear_contents()  # --overwrite, or nothing there but a lock
            with open(os.path.join(out, "config.json"), "w") as f:
                json.dump(run_record(exp, preset, argv), f, indent=2)
        ckpt = Checkpoints(out, cfg.max_to_keep, args.checkpoint_staging)
        try:
            return run_epochs(args, exp, out, preset, ckpt, record, stop_after)
        finally:
            ckpt.close()


def run_epochs(args, exp, out: str, preset: str, ckpt, record: dict, stop_after: int | None) -> int:
    """Start or restore, run the remaining epochs with checkpoints, then write the summary and plots."""
    import jax
    import numpy as np
    from tqdm import tqdm

    from globex_jax.logging import MetricsLog, keep_rows_through
    from globex_jax.run import NonFiniteError

    cfg = exp.cfg
    t_start = time.perf_counter()

    def note(text: str, echo: bool = True) -> None:
        """Explains the silent first minutes (init, then the compile) on stderr (with `echo`, unless --quiet), and
        always in the run directory's `progress.log`, so that a run stopped before its first epoch says where."""
        with open(os.path.join(out, "progress.log"), "a") as f:
            f.write(f"{datetime.datetime.now().isoformat(timespec='seconds')} {text}\n")
        if echo and not args.quiet:
            print(text, file=sys.stderr, flush=True)

    if args.resume is not None:
        states, meta = ckpt.restore_latest(exp.abstract_state, record)
        start, wall_before = meta["epoch"], meta["wall_s"]
        if stop_after is not None and stop_after <= start:
            raise ConfigError(f"stop-after: epoch {stop_after} is already done ({out} is at epoch {start})")
        rows_all = keep_rows_through(out, start)
        # TensorBoard discards the earlier events from the first env step this process logs again.
        purge_step = int(np.max(jax.device_get(states.env_steps))) + 1
        print(f"resumed {out} from epoch {start} of {cfg.epochs} ({ckpt.path(start)})", file=sys.stderr)
        note(f"resumed from epoch {start} of {cfg.epochs}", echo=False)  # the line above is its stderr note
    else:
        start, wall_before, rows_all, purge_step = 0, 0.0, [], None
    # A fresh run compiles the epoch alongside init (Experiment.init_state_compiling) unless told not to.
    alongside = args.resume is None and not args.compile_after_init
    cached = "read back from the compilation cache when this program ran before"
    if args.resume is None:
        note(f"init: {len(exp.specs)} run(s) of {cfg.algo} on {cfg.env}: networks, buffers and the initial "
             "collection" + (f", with the epoch compiling alongside ({cached})" if alongside else ""))
        if alongside:
            states, init_s = exp.init_state_compiling()
        else:
            states = exp.init_state()
    if not alongside:
        jax.block_until_ready(states)
        init_s = time.perf_counter() - t_start
    compile_s = 0.0
    if start < cfg.epochs:
        note(f"init took {init_s:.1f} s" + ("" if alongside else f"; compiling the epoch ({cached})"))
        compile_s = exp.compile(states)
        note(f"compiled in {compile_s:.1f} s (tracing and lowering {exp.lower_s:.1f} s, XLA "
             f"{compile_s - exp.lower_s:.1f} s)" + (f"; init and compile together {exp.startup_s:.1f} s"
                                                    if alongside else ""))
    log = MetricsLog(out, [k for k, _ in exp.specs[0].swept], purge_step)
    bar = tqdm(total=cfg.epochs, initial=start, desc=f"{cfg.algo}/{cfg.env}", disable=args.quiet,
               bar_format="{desc}: epoch {n_fmt}/{total_fmt} |{bar:20}| [{elapsed}, ETA {remaining}{postfix}]")
    resume_hint = f"resume with: python -m experiments.train --resume {out}"
    epoch_times: list[float] = []
    n_runs = len(exp.specs)
    latest = progress_returns([r["adapt_return"] for r in rows_all[-n_runs:]]) if rows_all else "-"
    t_loop = time.perf_counter()
    done = start
    try:
        with StopSignal() as stop:
            for e in range(start, cfg.epochs):
                t0 = time.perf_counter()
                states, metrics = exp.epoch(states, e)
                epoch_times.append(time.perf_counter() - t0)
                exp.check_finite(metrics, e)  # before anything of this epoch is logged or saved
                wall_s = wall_before + time.perf_counter() - t_start
                rows = exp.rows(metrics, e, wall_s)
                log.write(rows)
                rows_all.extend(rows)
                done = e + 1
                stopping = stop.signum is not None or done == stop_after
                if done % cfg.checkpoint_every == 0 or done == cfg.epochs or stopping:
                    ckpt.save(done, states, dict(record, wall_s=wall_s, devices=exp.devices))
                if rows:
                    latest = progress_returns([r["adapt_return"] for r in rows])
                bar.set_postfix_str(f"env steps {int(metrics['env_steps'][0])}, adapt_return {latest}",
                                    refresh=False)
                bar.update(1)
                if stopping:
                    break
    except NonFiniteError as err:
        good = ckpt.epochs()
        kept = (f"the last good checkpoint is epoch {good[-1]} ({ckpt.path(good[-1])})" if good
                else "no checkpoint was written before it")
        print(f"error: {err}; {kept}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:  # a second SIGINT: stop now, from the last complete checkpoint
        good = ckpt.epochs()
        print("interrupted; " + (f"{resume_hint} (from epoch {good[-1]})" if good else "no checkpoint was written"),
              file=sys.stderr)
        return 128 + signal.SIGINT
    finally:
        bar.close()
        log.close()
    if done < cfg.epochs:
        why = signal.Signals(stop.signum).name if stop.signum is not None else "--stop-after"
        print(f"stopped after epoch {done} of {cfg.epochs} ({why}), checkpoint saved; {resume_hint}",
              file=sys.stderr)
        print(f"this process: init {init_s:.1f} s, compile {compile_s:.1f} s, {len(epoch_times)} epochs in "
              f"{time.perf_counter() - t_loop:.1f} s", file=sys.stderr)
        return 128 + stop.signum if stop.signum is not None else 0

    summary = write_summary(exp, out, preset, states, rows_all, dict(
        resumed_from_epoch=start if args.resume is not None else None, epochs_run=len(epoch_times),
        init_s=round(init_s, 2), compile_s=round(compile_s, 2), lower_s=round(exp.lower_s, 2),
        startup_s=round(exp.startup_s if alongside else init_s + compile_s, 2),
        epoch_s=round(float(np.mean(epoch_times[1:] or epoch_times)), 3) if epoch_times else None,
        train_loop_s=round(time.perf_counter() - t_loop, 2),
        wall_s=round(wall_before + time.perf_counter() - t_start, 2)))
    if not args.quiet:
        print(results_table(summary))
        epoch_s = f"{summary['epoch_s']:.2f} s/epoch" if epoch_times else "no epochs left to run"
        print(f"compile {compile_s:.1f} s, {epoch_s}, wall {summary['wall_s']:.0f} s; outputs in {out}")
    return 0


def write_summary(exp, out: str, preset: str, states, rows_all: list[dict], timing: dict) -> dict:
    """summary.json and the plots of a finished run, from every metrics row (earlier processes' too)."""
    from experiments import plots

    cfg, specs = exp.cfg, exp.specs
    swept = [k for k, _ in specs[0].swept]
    traj = exp.trajectories(states) if isinstance(exp.env, PointRobot) else None  # the Fig. 3 plot
    plot_paths = plots.write_plots(out, rows_all, swept, cfg.env, cfg.algo, traj)
    runs = []
    for spec in specs:
        mine = [row for row in rows_all if row["seed"] == spec.seed
                and all(row[k] == v for k, v in spec.swept)]
        runs.append(dict(spec.as_dict(), **exp.finals(mine), env_steps=mine[-1]["env_steps"],
                         epochs=mine[-1]["epoch"], evictions=mine[-1]["evictions"]))
    summary = dict(env=cfg.env, algo=cfg.algo, preset=preset, eval_belief=cfg.eval_belief, swept_fields=swept,
                   runs=runs, devices=exp.devices, **timing,
                   plots=[os.path.basename(p) for p in plot_paths])
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


if __name__ == "__main__":
    sys.exit(main())

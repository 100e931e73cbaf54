"""Run a benchmark suite: the groups of a TOML file that are not done yet, then the report of them all.

    python -m experiments.benchmark SUITE.toml [--seeds 3,4] [--group NAME ...] [--runs-dir DIR] [--out DIR]
        [--dry-run] [--allow-commit-mismatch]

A suite file (experiments/suites/*.toml):

    runs_dir = "runs/quick"        # each group trains into runs_dir/<group name>
    out = "results/quick"          # the report's directory
    [defaults]                     # keys every group gets unless it sets them
    preset = "cpu"
    seeds = [0, 1, 2]
    [schedules.short]              # a named schedule: config overrides that a group takes with schedule = "short"
    epochs = 25
    [[group]]
    name = "point-robot-globex"
    env = "point-robot"
    algo = "globex"
    schedule = "short"
    overrides = { c_mi = 0.05 }    # field = value, any config field (SPEC section 7); after the schedule's
    sweep = { beta_g = [0.1, 1] }  # optional: traced fields, vmapped with the seeds in one program

Every group is validated (config and environment, nothing compiled) and every existing run directory checked
against it before anything runs. Then, per group, one `python -m experiments.train` process, one after another:
a directory with a summary.json of all epochs is skipped; one with checkpoints and no summary is resumed
(`--resume`); one that stopped before its first checkpoint is started again; a missing one is run. `--seeds`
runs one chunk of each chosen group into runs_dir/<name>-seeds-<a>-<b>..., whose seeds `report` merges with
the group's other directories. Finally `experiments.report` tables every finished directory of the suite.

Exit status: 0 done; 1 a training process failed (the rest of the suite is not run; run the command again
to resume); 2 bad input (the suite, a flag, or a directory made by another config), with one line on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
import math
import os
import re
import shlex
import subprocess
import sys
import tomllib

from experiments import report
from experiments.rundirs import NOT_COMPARED

SUITE_KEYS = {"runs_dir", "out", "defaults", "schedules", "group"}
GROUP_KEYS = {"name", "env", "algo", "preset", "seeds", "schedule", "overrides", "sweep"}


class SuiteError(ValueError):
    """A bad suite, flag or run directory: the message is one line that names it."""


@dataclasses.dataclass
class Group:
    """One suite group, validated: `overrides` are the CLI strings of its --set flags."""

    name: str
    env: str
    algo: str
    preset: str
    seeds: list[int]
    overrides: dict[str, str]
    sweep: dict[str, list[float]]
    config: dict  # the config train will build, as its config.json records it

    def runs(self, seeds: list[int]) -> list[dict]:
        """config.json's `runs` for these seeds: each seed crossed with each combination of swept values."""
        combos = list(itertools.product(*self.sweep.values())) if self.sweep else [()]
        return [{"seed": s, **dict(zip(self.sweep, combo))} for combo in combos for s in seeds]

    def train_args(self, seeds: list[int], out: str) -> list[str]:
        args = ["--env", self.env, "--algo", self.algo, "--preset", self.preset,
                "--seeds", ",".join(map(str, seeds)), "--out", out]
        for field, value in self.overrides.items():
            args += ["--set", f"{field}={value}"]
        for field, values in self.sweep.items():
            args += ["--sweep", f"{field}=" + ",".join(map(repr, values))]
        return args


@dataclasses.dataclass
class Suite:
    runs_dir: str
    out: str
    groups: list[Group]


def _cli_value(field: str, value) -> str:
    """A TOML value as train's --set parses it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    if isinstance(value, (int, float, str)):
        return str(value)
    raise SuiteError(f"{field}: expected a number, a string, true/false or a list of integers, got {value!r}")


def _seeds(where: str, seeds) -> list[int]:
    if (not isinstance(seeds, list) or not seeds
            or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds)):
        raise SuiteError(f"{where}: seeds must be a non-empty list of non-negative integers, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise SuiteError(f"{where}: seeds {seeds} repeat a seed")
    return list(seeds)


@functools.cache
def _env(name: str, newton_loop: str = "while"):
    """The environment of that name, built once per process (an MJX model takes seconds to load)."""
    from envs.registry import make_env

    return make_env(name, newton_loop)


def _group(raw: dict, defaults: dict, schedules: dict, index: int) -> Group:
    """One group of the suite, validated as train would validate it (nothing compiles)."""
    from globex_jax.config import TRACED_FIELDS, ConfigError, coerce_value, make_config, validate

    g = dict(defaults, **raw)
    where = f"group {g.get('name', index + 1)!s}"
    unknown = sorted(set(g) - GROUP_KEYS)
    if unknown:
        raise SuiteError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(GROUP_KEYS))}")
    missing = sorted({"name", "env", "algo", "preset", "seeds"} - set(g))
    if missing:
        raise SuiteError(f"{where}: missing key(s) {', '.join(missing)}")
    if not isinstance(g["name"], str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", g["name"]):
        raise SuiteError(f"{where}: name must be a directory name of letters, digits, '.', '_' and '-'")
    for key in ("overrides", "sweep"):
        if not isinstance(g.get(key, {}), dict):
            raise SuiteError(f"{where}: {key} must be a table of field = value, got {g[key]!r}")
    overrides = {}
    if "schedule" in g:
        if g["schedule"] not in schedules:
            raise SuiteError(f"{where}: schedule {g['schedule']!r} is not among the suite's schedules "
                             f"({', '.join(sorted(schedules)) or 'none'})")
        overrides.update(schedules[g["schedule"]])
    overrides.update(g.get("overrides", {}))
    sweep = g.get("sweep", {})
    try:
        env = _env(g["env"])
        cli = {k: _cli_value(k, v) for k, v in overrides.items()}
        for field in ("env", "algo"):
            if field in cli:
                raise ConfigError(f"{field}: set it as the group's {field} key, not an override")
        typed = {k: coerce_value(k, v) for k, v in cli.items()}
        cfg = make_config(g["env"], g["algo"], g["preset"], typed, episode_length=env.episode_length)
        if cfg.newton_loop != "while":
            env = _env(g["env"], cfg.newton_loop)
        validate(cfg, env)
        for field, values in sweep.items():
            if field not in TRACED_FIELDS:
                raise ConfigError(f"sweep: {field!r} cannot be swept; sweepable fields: {', '.join(TRACED_FIELDS)}")
            if (not isinstance(values, list) or not values or any(
                    isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in values)):
                raise ConfigError(f"sweep: {field} needs a non-empty list of finite numbers, got {values!r}")
            if len(set(values)) != len(values):
                raise ConfigError(f"sweep: {field} repeats a value in {values}")
        sweep = {k: [float(v) for v in vs] for k, vs in sweep.items()}
        for combo in itertools.product(*sweep.values()):
            validate(cfg.replace(**dict(zip(sweep, combo))), env)
    except (ConfigError, ValueError) as e:  # make_env's unknown name is a ValueError
        raise SuiteError(f"{where}: {e}") from None
    return Group(g["name"], g["env"], g["algo"], g["preset"], _seeds(where, g["seeds"]), cli, sweep, cfg.to_dict())


def load_suite(path: str) -> Suite:
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise SuiteError(f"suite: {path} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise SuiteError(f"suite: {path} is not valid TOML ({e})") from None
    unknown = sorted(set(raw) - SUITE_KEYS)
    if unknown:
        raise SuiteError(f"suite: unknown key(s) {', '.join(unknown)} in {path}; allowed: "
                         f"{', '.join(sorted(SUITE_KEYS))}")
    for key in ("runs_dir", "out"):
        if not isinstance(raw.get(key), str):
            raise SuiteError(f"suite: {path} needs {key} = \"DIR\"")
    schedules = raw.get("schedules", {})
    if (not isinstance(raw.get("defaults", {}), dict) or not isinstance(schedules, dict)
            or not all(isinstance(v, dict) for v in schedules.values())):
        raise SuiteError(f"suite: in {path}, [defaults] and each [schedules.NAME] must be tables of key = value")
    if not isinstance(raw.get("group"), list) or not all(isinstance(g, dict) for g in raw["group"]):
        raise SuiteError(f"suite: {path} has no [[group]] tables")
    groups = [_group(g, raw.get("defaults", {}), schedules, i) for i, g in enumerate(raw["group"])]
    names = [g.name for g in groups]
    for name in names:
        if names.count(name) > 1:
            raise SuiteError(f"suite: group name {name!r} appears twice")
    _refuse_shared_runs(groups)
    return Suite(raw["runs_dir"], raw["out"], groups)


def _refuse_shared_runs(groups: list[Group]) -> None:
    """Two groups that train one seed of one config would give the report a seed twice, which it refuses."""
    seen: dict[tuple, str] = {}
    for g in groups:
        for run in g.runs(g.seeds):
            swept = {k: v for k, v in run.items() if k != "seed"}
            config = {k: v for k, v in dict(g.config, **swept).items() if k not in NOT_COMPARED}
            key = (g.preset, json.dumps(config, sort_keys=True), run["seed"])
            if key in seen:
                raise SuiteError(f"suite: groups {seen[key]} and {g.name} both train seed {run['seed']} of one "
                                 f"config{''.join(f', {k}={v:g}' for k, v in swept.items())}; drop it from one")
            seen[key] = g.name


@dataclasses.dataclass
class Step:
    group: Group
    dir: str
    seeds: list[int]
    action: str  # "skip" (done), "resume", "restart" (no checkpoint yet) or "run"

    def command(self) -> list[str] | None:
        if self.action == "skip":
            return None
        if self.action == "resume":
            return ["-m", "experiments.train", "--resume", self.dir]
        extra = ["--overwrite"] if self.action == "restart" else []
        return ["-m", "experiments.train", *self.group.train_args(self.seeds, self.dir), *extra]


def _read_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def is_done(run_dir: str) -> bool:
    """summary.json is there and every run in it reached the planned epochs."""
    summary = _read_json(os.path.join(run_dir, "summary.json")) or {}
    record = _read_json(os.path.join(run_dir, "config.json")) or {}
    planned, runs = record.get("config", {}).get("epochs"), summary.get("runs") or []
    return bool(runs) and all(r.get("epochs") == planned for r in runs)


def _has_checkpoint(run_dir: str) -> bool:
    # A complete checkpoint is a directory named by its epoch; orbax's unfinished ones carry a suffix.
    ckpt = os.path.join(run_dir, "checkpoints")
    return os.path.isdir(ckpt) and any(name.isdigit() for name in os.listdir(ckpt))


def _same_runs(a: list[dict], b: list[dict]) -> bool:
    def key(r):
        return tuple(sorted((k, float(v)) for k, v in r.items()))

    return sorted(map(key, a)) == sorted(map(key, b))


def decide(group: Group, run_dir: str, seeds: list[int]) -> Step:
    """What to do with one group's directory; refuses a directory made by another config."""
    if not os.path.isdir(run_dir) or not os.listdir(run_dir):
        return Step(group, run_dir, seeds, "run")
    record = _read_json(os.path.join(run_dir, "config.json"))
    if not isinstance(record, dict) or "config" not in record:
        raise SuiteError(f"group {group.name}: {run_dir} exists but has no readable config.json; move it away")
    from globex_jax.config import UNUSED_BY_ALGO

    unread = set(UNUSED_BY_ALGO.get(group.config.get("algo"), ()))
    for field in sorted(set(record["config"]) | set(group.config)):
        there, here = record["config"].get(field), group.config.get(field)
        if field not in record["config"] and field in unread:
            continue  # a field added after the run was made, which this algorithm never reads
        if there != here:
            raise SuiteError(f"{field}: {run_dir} was made with {field}={there!r} but group {group.name} of the "
                             f"suite has {here!r}; move the directory away or make the suite match it")
    if not _same_runs(record.get("runs", []), group.runs(seeds)):
        raise SuiteError(f"seeds: {run_dir} holds the runs {record.get('runs')} but group {group.name} asks for "
                         f"{group.runs(seeds)}; move the directory away or make the suite match it")
    if is_done(run_dir):
        return Step(group, run_dir, seeds, "skip")
    return Step(group, run_dir, seeds, "resume" if _has_checkpoint(run_dir) else "restart")


def chunk_dir(runs_dir: str, name: str, seeds: list[int]) -> str:
    return os.path.join(runs_dir, f"{name}-seeds-" + "-".join(map(str, sorted(seeds))))


def plan(suite: Suite, runs_dir: str, chosen: list[str], seeds: list[int] | None) -> list[Step]:
    known = [g.name for g in suite.groups]
    for name in chosen:
        if name not in known:
            raise SuiteError(f"group: no group {name!r} in the suite; its groups: {', '.join(known)}")
    steps = []
    for g in suite.groups:
        if chosen and g.name not in chosen:
            continue
        if seeds is None:
            steps.append(decide(g, os.path.join(runs_dir, g.name), g.seeds))
            continue
        outside = sorted(set(seeds) - set(g.seeds))
        if outside:
            raise SuiteError(f"seeds: {','.join(map(str, outside))} not among group {g.name}'s seeds {g.seeds}")
        steps.append(decide(g, chunk_dir(runs_dir, g.name, seeds), seeds))
    return steps


def report_dirs(suite: Suite, runs_dir: str) -> list[str]:
    """Every finished directory of the suite's groups: the whole group's and its seed chunks'."""
    out = []
    for g in suite.groups:
        whole = os.path.join(runs_dir, g.name)
        chunks = sorted(os.path.join(runs_dir, d) for d in (os.listdir(runs_dir) if os.path.isdir(runs_dir) else [])
                        if re.fullmatch(re.escape(g.name) + r"-seeds(-\d+)+", d))
        out += [d for d in [whole, *chunks] if is_done(d)]
    return out


def vary_fields(suite: Suite) -> list[str]:
    """Config fields whose values tell apart groups of the same env, algorithm and preset (ablations)."""
    fields = set()
    for _, same in itertools.groupby(sorted(suite.groups, key=lambda g: (g.env, g.algo, g.preset)),
                                     key=lambda g: (g.env, g.algo, g.preset)):
        same = list(same)
        for field in same[0].config:
            if len({repr(g.config[field]) for g in same}) > 1:
                fields.add(field)
    return sorted(fields)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.benchmark", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("suite", metavar="SUITE.toml")
    p.add_argument("--seeds", help="run only these seeds of each chosen group (comma-separated), in a directory "
                                   "of their own")
    p.add_argument("--group", dest="groups", action="append", default=[], metavar="NAME",
                   help="run only this group (repeatable); the report still covers the whole suite")
    p.add_argument("--runs-dir", dest="runs_dir", help="in place of the suite's runs_dir")
    p.add_argument("--out", help="the report's directory, in place of the suite's out")
    p.add_argument("--dry-run", action="store_true", help="print what would run, run nothing")
    p.add_argument("--allow-commit-mismatch", action="store_true", help="passed on to the report")
    return p


def _parse_seeds(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return _seeds("--seeds", [int(s) for s in text.split(",")])
    except ValueError:
        raise SuiteError(f"--seeds: expected comma-separated non-negative integers, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        suite = load_suite(args.suite)
        runs_dir, out = args.runs_dir or suite.runs_dir, args.out or suite.out
        steps = plan(suite, runs_dir, args.groups, _parse_seeds(args.seeds))
    except SuiteError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    vary = vary_fields(suite)
    options = ["--out", out, *(["--vary", ",".join(vary)] if vary else []),
               *(["--allow-commit-mismatch"] if args.allow_commit_mismatch else [])]
    for step in steps:
        cmd = step.command()
        print(f"{step.group.name}: {step.action} {step.dir}" + (f": python {shlex.join(cmd)}" if cmd else ""),
              flush=True)
    if args.dry_run:
        print(f"then: python -m experiments.report <every finished directory of the suite in {runs_dir}> "
              + shlex.join(options))
        return 0
    # The children import this checkout's packages wherever the suite is run from.
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    for step in steps:
        cmd = step.command()
        if cmd is None:
            continue
        code = subprocess.call([sys.executable, *cmd], env=env)
        if code != 0:
            print(f"error: group {step.group.name}: experiments.train exited {code} ({step.dir}); run the same "
                  "command again to resume the suite", file=sys.stderr)
            return 1
    dirs = report_dirs(suite, runs_dir)
    if not dirs:
        print(f"no finished run directory of the suite in {runs_dir} to report", file=sys.stderr)
        return 0
    return report.main([*dirs, *options])


if __name__ == "__main__":
    sys.exit(main())

"""Reading run directories (what `experiments.train` writes) and grouping their runs for a report.

Only the directories' files are read (config.json, metrics.jsonl and the optional per-run files such as
ood.json), never a checkpoint or the trainer, so that a table can be made from runs made on another machine.

A run is one (seed, swept values) of a directory. Runs form one group when they share the env, the algorithm,
the preset and the values of the variant fields (the swept fields, and any named with `vary`); within a group
only the seed may differ: any other config field that differs is refused, naming it, as is a seed that appears
twice, runs that end at different epochs, and (unless allowed) runs made at different git commits.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import Counter
from collections.abc import Callable, Iterable

from experiments.stats import final_performance
from globex_jax.metrics_file import DamagedMetrics, read_rows


class ReportError(ValueError):
    """Bad input for a report: the message is one line that names the directory or field."""


# Fields that change what a run saves, not what it learns: runs that differ only in them still merge.
NOT_COMPARED = ("checkpoint_every", "max_to_keep")
# Config fields added after runs were recorded, with the value the earlier code ran: a config.json without the
# field reads as having that value, so old and new runs still compare.
ADDED_FIELDS = {"newton_loop": "while", "compute_dtype_scope": "all"}

# Per-run scalars computed from the metrics rows: final performance of each key that the rows carry.
ROW_METRICS = ("adapt_return", "adapt_return_chain", "success_rate")


def _run_key(record: dict, swept_fields: Iterable[str]) -> tuple:
    """(seed, ((field, value), ...)) of a run record or a metrics row."""
    return int(record["seed"]), tuple((k, float(record[k])) for k in sorted(swept_fields))


def _read_ood(path: str, swept_fields: list[str]) -> dict[tuple, float]:
    """ood.json, as the evaluate command writes it: {"runs": [{"seed": 0, <swept fields>..., "adapt_return": x}]}."""
    with open(path) as f:
        record = json.load(f)
    return {_run_key(r, swept_fields): float(r["adapt_return"]) for r in record["runs"]}


# Per-run scalars read from other files of a run directory, where the file is there:
# name -> (file name, reader(path, swept fields) returning {run key: value}).
RUN_FILE_METRICS: dict[str, tuple[str, Callable[[str, list[str]], dict[tuple, float]]]] = {
    "ood_adapt_return": ("ood.json", _read_ood),
}


@dataclasses.dataclass
class Run:
    """One (seed, swept values) of one run directory."""

    dir: str
    seed: int
    swept: dict[str, float]
    config: dict  # the config this run trained with: the directory's, with its swept values in place
    preset: str
    rows: list[dict]  # its metrics rows, in epoch order
    git: dict | None  # {"commit": ..., "dirty": bool}, or None where config.json has no git record
    versions: dict
    device: str
    scalars: dict[str, float]  # per-run statistics: final performance of ROW_METRICS, RUN_FILE_METRICS

    @property
    def env(self) -> str:
        return self.config["env"]

    @property
    def algo(self) -> str:
        return self.config["algo"]

    def where(self) -> str:
        swept = "".join(f", {k}={v:g}" for k, v in sorted(self.swept.items()))
        return f"{self.dir} (seed {self.seed}{swept})"


def _load_json(path: str, what: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise ReportError(f"{what}: {path} not found; is it a run directory written by experiments.train?") from None
    except json.JSONDecodeError as e:
        raise ReportError(f"{what}: {path} is not valid JSON ({e})") from None


def _metrics_rows(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise ReportError(f"metrics: {run_dir} has no metrics.jsonl; no epoch of it was evaluated")
    try:
        rows = read_rows(path)
    except DamagedMetrics as e:
        raise ReportError(str(e)) from None
    if not rows:
        raise ReportError(f"metrics: {path} is empty; no epoch of {run_dir} was evaluated")
    return rows


def _read_run_file(run_dir: str, file: str, reader, swept_fields: list[str]) -> dict[tuple, float]:
    path = os.path.join(run_dir, file)
    try:
        return reader(path, swept_fields)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ReportError(f"{file}: {path} is damaged ({type(e).__name__}: {e})") from None


def load_run_dir(run_dir: str) -> list[Run]:
    """Every run of one directory, with its metrics rows and per-run scalars."""
    if not os.path.isdir(run_dir):
        raise ReportError(f"run directory: {run_dir} is not a directory")
    record = _load_json(os.path.join(run_dir, "config.json"), "config")
    rows = _metrics_rows(run_dir)
    try:
        return _runs(run_dir, record, rows)
    except ReportError:
        raise
    except KeyError as e:
        raise ReportError(f"config: {run_dir} is damaged: a record has no {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise ReportError(f"config: {run_dir} is damaged ({type(e).__name__}: {e})") from None


def _row_scalars(rows: list[dict]) -> dict[str, float]:
    """The final performance of every row metric that each of a run's rows has."""
    return {m: final_performance([r[m] for r in rows]) for m in ROW_METRICS if all(m in r for r in rows)}


def _runs(run_dir: str, record: dict, rows: list[dict]) -> list[Run]:
    # A tied sweep (`--sweep beta_g,beta_l=...`) is recorded under the key "beta_g,beta_l": each field is swept.
    config = dict(ADDED_FIELDS, **record["config"])
    swept_fields = sorted({f for key in record.get("sweep", {}) for f in key.split(",")})
    by_run: dict[tuple, list[dict]] = {}
    for row in rows:
        by_run.setdefault(_run_key(row, swept_fields), []).append(row)
    extra = {name: _read_run_file(run_dir, file, reader, swept_fields)
             for name, (file, reader) in RUN_FILE_METRICS.items() if os.path.exists(os.path.join(run_dir, file))}
    runs = []
    for spec in record["runs"]:
        key = _run_key(spec, swept_fields)
        seed, swept = key[0], dict(key[1])
        mine = sorted(by_run.get(key, []), key=lambda r: r["epoch"])
        if not mine:
            raise ReportError(f"metrics: {run_dir}/metrics.jsonl has no rows for seed {seed}"
                              + "".join(f", {k}={v:g}" for k, v in swept.items()))
        scalars = _row_scalars(mine)
        scalars.update({name: values[key] for name, values in extra.items() if key in values})
        runs.append(Run(dir=run_dir, seed=seed, swept=swept, config=dict(config, **swept), preset=record["preset"],
                        rows=mine, git=record.get("git"), versions=record["versions"], device=record["device"],
                        scalars=scalars))
    return runs


def cut_at_epoch(runs: list[Run], epoch: int) -> tuple[list[Run], list[str]]:
    """Every run as it stood at `epoch`: its metrics rows up to that epoch and their final performance. The
    per-run files (ood.json), measured at a run's end, are left out, with a note; a run that ends before `epoch`
    is refused."""
    if epoch < 1:
        raise ReportError(f"epochs: must be positive, got {epoch}")
    out, dropped = [], set()
    for run in runs:
        if run.rows[-1]["epoch"] < epoch:
            raise ReportError(f"epochs: {run.where()} ends at epoch {run.rows[-1]['epoch']}, before epoch {epoch}; "
                              "resume it (train --resume) or cut at an earlier epoch")
        rows = [r for r in run.rows if r["epoch"] <= epoch]
        scalars = _row_scalars(rows)
        dropped |= set(run.scalars) - set(ROW_METRICS)
        out.append(dataclasses.replace(run, rows=rows, scalars=scalars))
    notes = [f"cut at epoch {epoch}: {', '.join(sorted(dropped))} (measured at the runs' end) left out"] if dropped \
        else []
    return out, notes


@dataclasses.dataclass
class Group:
    """Runs that differ only in their seed."""

    env: str
    algo: str
    preset: str
    variant: tuple[tuple[str, object], ...]  # (field, value) of the variant fields
    runs: list[Run]  # sorted by seed
    # Set by group_runs: the variant fields in which it departs from its env's other groups of its algorithm,
    # and its label (the algorithm, then those).
    departs: tuple[tuple[str, object], ...] = ()
    label: str = ""

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]

    @property
    def epochs(self) -> int:
        """The last evaluated epoch (the same for every run of the group)."""
        return self.runs[0].rows[-1]["epoch"]

    @property
    def planned_epochs(self) -> int:
        return self.runs[0].config["epochs"]

    @property
    def env_steps(self) -> int:
        return self.runs[0].rows[-1]["env_steps"]

    def scalar(self, name: str) -> dict[int, float] | None:
        """{seed: value} of a per-run scalar, or None unless every run has it."""
        if not all(name in r.scalars for r in self.runs):
            return None
        return {r.seed: r.scalars[name] for r in self.runs}


def _describe(group_key: tuple) -> str:
    env, algo, preset, variant = group_key
    return f"{algo} on {env} ({preset} preset{''.join(f', {k}={v}' for k, v in variant)})"


def _check_same_config(first: Run, run: Run, vary: Iterable[str], what: str) -> None:
    a, b = first.config, run.config
    for field in sorted(set(a) | set(b)):
        if field in NOT_COMPARED or a.get(field) == b.get(field):
            continue
        hint = "" if field in vary else f"; pass --vary {field} to report them as separate variants"
        raise ReportError(f"{field}: {first.where()} has {a.get(field)!r} and {run.where()} has {b.get(field)!r}, "
                          f"but runs of {what} may differ only in the seed{hint}")


def group_runs(runs: list[Run], vary: Iterable[str] = (), allow_commit_mismatch: bool = False) -> list[Group]:
    """Runs grouped by (env, algorithm, preset, variant fields), each group checked; sorted by env and label."""
    vary = sorted(set(vary) | {k for r in runs for k in r.swept})
    known = {k for r in runs for k in r.config}
    for field in vary:
        if field not in known:
            raise ReportError(f"vary: {field!r} is not a config field of these runs")
    by_key: dict[tuple, list[Run]] = {}
    for run in runs:
        variant = tuple((k, _hashable(run.config.get(k))) for k in vary)
        by_key.setdefault((run.env, run.algo, run.preset, variant), []).append(run)
    groups = []
    for key, members in by_key.items():
        what = _describe(key)
        members.sort(key=lambda r: r.seed)
        for prev, run in zip(members, members[1:]):
            if prev.seed == run.seed:
                raise ReportError(f"seeds: seed {run.seed} of {what} appears twice, in {prev.where()} and "
                                  f"{run.where()}")
        for run in members[1:]:
            _check_same_config(members[0], run, vary, what)
        by_end = sorted(members, key=lambda r: r.rows[-1]["epoch"])
        first, last = by_end[0], by_end[-1]
        if first.rows[-1]["epoch"] != last.rows[-1]["epoch"]:
            raise ReportError(f"epochs: runs of {what} end at different epochs ({first.where()} at "
                              f"{first.rows[-1]['epoch']}, {last.where()} at {last.rows[-1]['epoch']}); resume the "
                              "shorter ones (train --resume) or report them apart")
        commits = {r.git["commit"]: r for r in members if r.git is not None and r.git.get("commit") is not None}
        if len(commits) > 1 and not allow_commit_mismatch:
            (c1, r1), (c2, r2) = list(commits.items())[:2]
            raise ReportError(f"git: runs of {what} were made at different commits ({r1.dir} at {c1}, {r2.dir} at "
                              f"{c2}); pass --allow-commit-mismatch to merge them anyway")
        groups.append(Group(key[0], key[1], key[2], key[3], members))
    _label(groups)
    return sorted(groups, key=lambda g: (g.env, g.label))


def _hashable(value):
    return tuple(value) if isinstance(value, list) else value


def _label(groups: list[Group]) -> None:
    """Each group's label: its algorithm, the preset where its env has several, and the variant fields in which
    it departs from the env's other groups of that algorithm: from the value most of them share where one does
    (an ablation's baseline), else every such field."""
    for g in groups:
        same_env = [h for h in groups if h.env == g.env]
        same_algo = [h for h in same_env if h.algo == g.algo and h.preset == g.preset]
        shown = []
        for i, (field, value) in enumerate(g.variant):
            counts = Counter(h.variant[i][1] for h in same_algo)
            (common, n), *rest = counts.most_common()
            if rest and (value != common or n == rest[0][1]):
                shown.append((field, value))
        g.departs = tuple(shown)
        parts = [g.algo] + ([f"{g.preset} preset"] if len({h.preset for h in same_env}) > 1 else [])
        g.label = ", ".join(parts + [f"{field}={_show(value)}" for field, value in shown])


def _show(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)

"""Results tables and figures from run directories, with statistics over seeds.

    python -m experiments.report RUN_DIR... --out results/NAME [--baseline pearl] [--vary FIELD,...]
        [--seeds S,S,...] [--epochs N] [--allow-commit-mismatch] [--bootstrap-reps N]

Runs (each seed and swept value of each directory) are grouped by env, algorithm, preset and variant fields
(the swept fields and those named by --vary); the seeds of a group may come from several directories. Writes to
--out:
- table.md and table.csv: per env and group, the seeds, epochs, env steps, final performance (the mean
  adapt_return over each run's last 10 evaluations) as mean +- 95% CI (Student t over seeds) and as the IQM with
  its stratified-bootstrap 95% CI (rliable); every other algorithm against the baseline, one-sided (paired t-test
  by seed, or Welch's test where the seeds differ), with p-value and effect size; the packages, machine and commit
  of each group. Optional per-run statistics (adapt_return_chain, success_rate, ood.json's OOD return) get the
  same columns where every run of a group has them.
- fig5_curves.png and .pdf (Fig. 5): per env, adapt_return against env steps, the mean over seeds with a 95% CI
  band, one colour per algorithm; fig5_success_rate.png and .pdf the same for success_rate (its band clipped to
  [0, 1]), for the groups whose runs report it (envs with a success flag: MetaWorld), and no file where none
  does.
- Fig. 4, for each group whose run directories have an embeddings.npz (`experiments.evaluate --embeddings`):
  fig4_<env>_<group>_tsne (a t-SNE of each run's adapted z_g posterior means over its test tasks, coloured by the
  task parameter) and, where there is a local embedding (GLOBEX), fig4_<env>_<group>_local (each z_l dimension
  against the step of the adaptation episode for three tasks of each run, the distance to the goal or velocity
  error on a twin axis). A directory without embeddings.npz is noted and left out.
- Figs. 7-10 (ablations), for every set of groups of one env and algorithm that differ only in c_mi (fig7_c_mi_
  <env>), local_encoder (fig8_local_encoder_<env>), local_prior (fig9_local_prior_<env>), or
  sample_global_embedding and sample_local_embedding (fig10_sample_embedding_<env>, section V-D's four variants);
  any other variant field gets ablation_<field>_<env>. Each: adapt_return curves (mean over seeds, 95% CI band,
  one colour per value) beside a bar chart of final performance (mean over seeds, Student-t 95% CI, a dot per
  seed).

Reads only the run directories' files (never a checkpoint, never the trainer). Exit status: 0 written; 2 bad input
(a missing directory, no metrics, a merge refused), with one line on stderr naming the problem.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import sys

from experiments import stats
from experiments.rundirs import (ROW_METRICS, RUN_FILE_METRICS, Group, ReportError, _show, cut_at_epoch, group_runs,
                                 load_run_dir)

METRIC_TITLES = {
    "adapt_return": "adapt_return",
    "adapt_return_chain": "adapt_return (chain)",
    "success_rate": "success_rate",
    "ood_adapt_return": "OOD adapt_return",
}
METRICS = ROW_METRICS + tuple(RUN_FILE_METRICS)


@dataclasses.dataclass
class GroupStats:
    group: Group
    intervals: dict[str, tuple[stats.Interval, stats.Interval]]  # metric -> (mean with t CI, IQM with bootstrap CI)
    baseline: Group | None = None
    tests: dict[str, stats.Test] = dataclasses.field(default_factory=dict)  # metric -> test against the baseline


def summarize(groups: list[Group], baseline: str, reps: int) -> tuple[list[GroupStats], list[str]]:
    """The statistics of every group and its test against its baseline group, and notes on what is missing."""
    notes: list[str] = []
    out = []
    for g in groups:
        intervals = {}
        for m in METRICS:
            values = g.scalar(m)
            if values is not None:
                v = [values[s] for s in g.seeds]
                intervals[m] = (stats.mean_ci(v), stats.iqm_ci(v, reps=reps))
            elif any(m in r.scalars for r in g.runs):
                lacking = ", ".join(r.where() for r in g.runs if m not in r.scalars)
                notes.append(f"{g.env}, {g.label}: no {m} column, since {lacking} lacks it")
        out.append(GroupStats(g, intervals))
    for gs in out:
        g = gs.group
        if g.algo == baseline:
            continue
        candidates = [h for h in groups if h.env == g.env and h.preset == g.preset and h.algo == baseline]
        if len(candidates) > 1:  # variants of the baseline too: compare like with like
            candidates = [h for h in candidates if h.variant == g.variant]
        if len(candidates) != 1:
            notes.append(f"{g.env}, {g.label}: no test, since {'no' if not candidates else 'more than one'} "
                         f"{baseline} group of the {g.preset} preset matches it")
            continue
        gs.baseline = b = candidates[0]
        for m in gs.intervals:
            if b.scalar(m) is not None:
                gs.tests[m] = stats.compare(g.scalar(m), b.scalar(m))
    if groups and not any(g.algo == baseline for g in groups):
        notes.append(f"no {baseline} runs: no tests against the baseline")
    return out, notes


def _mean_cell(iv: stats.Interval) -> str:
    if iv.low is None:
        return f"{iv.estimate:.2f} ({iv.note})"
    return f"{iv.estimate:.2f} ± {(iv.high - iv.low) / 2:.2f}"


def _iqm_cell(iv: stats.Interval) -> str:
    if iv.low is None:
        return f"{iv.estimate:.2f} ({iv.note})"
    return f"{iv.estimate:.2f} [{iv.low:.2f}, {iv.high:.2f}]"


def _seeds(seeds: list[int]) -> str:
    return " ".join(str(s) for s in seeds)


def _test_kind(t: stats.Test) -> str:
    return f"paired, {t.n_a} seeds" if t.kind == "paired" else f"Welch, {t.n_a} vs {t.n_b} seeds"


def _epochs(g: Group) -> str:
    return str(g.epochs) if g.epochs == g.planned_epochs else f"{g.epochs} of {g.planned_epochs} (partial)"


def _provenance(g: Group) -> tuple[str, str, str, str]:
    """(run directories, commits, devices, packages) of a group."""
    dirs = list(dict.fromkeys(r.dir for r in g.runs))
    commits = []
    for d in dirs:
        git = next(r.git for r in g.runs if r.dir == d)
        commits.append("unknown (no git record)" if git is None or git.get("commit") is None
                       else f"{str(git.get('commit'))[:12]}{' (dirty)' if git.get('dirty') else ''}")
    packages = list(dict.fromkeys(", ".join(f"{k} {v}" for k, v in r.versions.items()) for r in g.runs))
    devices = sorted({r.device for r in g.runs})
    return "<br>".join(dirs), "<br>".join(dict.fromkeys(commits)), ", ".join(devices), "<br>".join(packages)


def figures_md(out: str, fig4: list, ablations: list) -> list[str]:
    """table.md's list of the figures beyond Fig. 5, and what each shows."""
    lines = []
    for f in fig4:
        names = ", ".join(f"`{os.path.basename(p)}`" for p in f.paths if p.endswith(".png"))
        seeds = " ".join(str(r.seed) for r in f.runs)
        lines.append(f"- Fig. 4, {f.group.env}, {f.group.label} (seeds {seeds}): {names}")
    for ab in ablations:
        fig = f"Fig. {ab.number}" if ab.number is not None else "Ablation"
        fixed = "".join(f", {k}={_show(v)}" for k, v in ab.fixed)
        bars = "; ".join(f"{b.label}: {b.height:.2f}" for b in ab.bars)
        lines.append(f"- {fig} ({ab.title}), {ab.env}, {ab.algo}{fixed}: `{os.path.basename(ab.stem)}.png`; "
                     f"final adapt_return {bars}")
    return lines


def table_md(summary: list[GroupStats], notes: list[str], baseline: str, reps: int, command: list[str],
             figure_lines: list[str] = ()) -> str:
    metrics = [m for m in METRICS if any(m in gs.intervals for gs in summary)]
    lines = [
        "# Results", "",
        f"Made by `{' '.join(command)}`.", "",
        f"Final performance: the mean of a run's last {stats.LAST_EVALUATIONS} evaluations. Over seeds: the mean "
        f"± the half-width of its {stats.CONFIDENCE:.0%} Student-t interval, and the interquartile mean (IQM) "
        f"[its {stats.CONFIDENCE:.0%} stratified-bootstrap interval: rliable, {reps} resamples, seed "
        f"{stats.BOOTSTRAP_SEED}]. Tests against {baseline}: one-sided (H1: the algorithm's mean is greater), the "
        "paired t-test by seed with Cohen's d_z (mean paired difference / its SD) where both have the same seeds, "
        "else Welch's t-test with Cohen's d_av (difference of means / root mean of the two variances).",
    ]
    for env in dict.fromkeys(gs.group.env for gs in summary):
        mine = [gs for gs in summary if gs.group.env == env]
        head = ["algorithm", "seeds", "epochs", "env steps"]
        for m in metrics:
            head += [f"{METRIC_TITLES[m]}: mean ± 95% CI", f"{METRIC_TITLES[m]}: IQM [95% CI]"]
        lines += ["", f"## {env}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for gs in mine:
            g = gs.group
            cells = [g.label, f"{len(g.seeds)} ({_seeds(g.seeds)})", _epochs(g), str(g.env_steps)]
            for m in metrics:
                mean, iqm = gs.intervals.get(m, (None, None))
                cells += [_mean_cell(mean), _iqm_cell(iqm)] if mean is not None else ["", ""]
            lines.append("| " + " | ".join(cells) + " |")
        tested = [(gs, m, t) for gs in mine for m, t in gs.tests.items()]
        if tested:
            lines += ["", "| algorithm | against | metric | test | difference of means | p (one-sided) "
                      "| effect size |", "|---|---|---|---|---|---|---|"]
            for gs, m, t in tested:
                p = f"{t.p:.3g}" if t.p is not None else f"n/a ({t.note})"
                effect = f"{t.effect_name} = {t.effect:.2f}" if t.effect is not None else "n/a"
                lines.append(f"| {gs.group.label} | {gs.baseline.label} | {METRIC_TITLES[m]} | {_test_kind(t)} | "
                             f"{t.difference:+.2f} | {p} | {effect} |")
    lines += ["", "## Provenance", "", "| env | group | run directories | commit | device | packages |",
              "|---|---|---|---|---|---|"]
    for gs in summary:
        lines.append(f"| {gs.group.env} | {gs.group.label} | " + " | ".join(_provenance(gs.group)) + " |")
    lines += ["", "## Figures", "", "- Fig. 5 (learning curves): `fig5_curves.png`", *figure_lines]
    unknown = sorted({r.dir for gs in summary for r in gs.group.runs
                      if r.git is None or r.git.get("commit") is None})
    if unknown:
        notes = notes + [f"commit unknown for {', '.join(unknown)}: config.json has no git record, so a merge "
                         "of their seeds could not be checked for the same commit"]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def table_rows(summary: list[GroupStats]) -> tuple[list[str], list[dict]]:
    """table.csv: one row per group, full precision; empty cells where a value does not exist."""
    metrics = [m for m in METRICS if any(m in gs.intervals for gs in summary)]
    fields = ["env", "preset", "algo", "group", "variant", "n_seeds", "seeds", "epochs", "planned_epochs", "env_steps"]
    for m in metrics:
        fields += [f"{m}_mean", f"{m}_ci_low", f"{m}_ci_high", f"{m}_iqm", f"{m}_iqm_low", f"{m}_iqm_high"]
    fields += ["baseline", "test", "effect_size"]
    for m in metrics:
        fields += [f"{m}_difference", f"{m}_statistic", f"{m}_p", f"{m}_effect"]
    rows = []
    for gs in summary:
        g = gs.group
        row = dict(env=g.env, preset=g.preset, algo=g.algo, group=g.label,
                   variant=" ".join(f"{k}={v}" for k, v in g.variant), n_seeds=len(g.seeds), seeds=_seeds(g.seeds),
                   epochs=g.epochs, planned_epochs=g.planned_epochs, env_steps=g.env_steps)
        for m, (mean, iqm) in gs.intervals.items():
            row.update({f"{m}_mean": mean.estimate, f"{m}_ci_low": mean.low, f"{m}_ci_high": mean.high,
                        f"{m}_iqm": iqm.estimate, f"{m}_iqm_low": iqm.low, f"{m}_iqm_high": iqm.high})
        if gs.baseline is not None:
            row["baseline"] = gs.baseline.label
        for m, t in gs.tests.items():
            row.update(test=t.kind, effect_size=t.effect_name)
            row.update({f"{m}_difference": t.difference, f"{m}_statistic": t.statistic, f"{m}_p": t.p,
                        f"{m}_effect": t.effect})
        rows.append({k: ("" if v is None else v) for k, v in row.items()})
    return fields, rows


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories written by experiments.train")
    p.add_argument("--out", required=True, help="output directory, e.g. results/NAME")
    p.add_argument("--baseline", default="pearl", help="the algorithm the others are tested against; default pearl")
    p.add_argument("--vary", action="append", default=[], metavar="FIELD,...",
                   help="config fields whose values tell groups apart (as swept fields do), e.g. c_mi for "
                        "ablation runs made with --set; repeatable")
    p.add_argument("--seeds", default=None, metavar="S,S,...",
                   help="only these seeds of the run directories (e.g. the compared seeds of a calibration grid)")
    p.add_argument("--allow-commit-mismatch", action="store_true",
                   help="merge the seeds of runs made at different git commits")
    p.add_argument("--epochs", type=int, default=None, metavar="N",
                   help="every run as it stood at epoch N (its rows up to N), so that groups that ran for different "
                        "lengths compare at one epoch; Fig. 4 and ood.json, made at a run's end, are left out")
    p.add_argument("--bootstrap-reps", type=int, default=stats.BOOTSTRAP_REPS,
                   help=f"resamples of the IQM's bootstrap interval; default {stats.BOOTSTRAP_REPS}")
    return p


def report(args, command: list[str]) -> tuple[list[str], list[str]]:
    """Write the table and figures; returns the paths written and the notes on figures left out."""
    from experiments import figures

    if args.bootstrap_reps <= 0:
        raise ReportError(f"bootstrap-reps: must be positive, got {args.bootstrap_reps}")
    runs = [run for d in args.run_dirs for run in load_run_dir(d)]
    if args.seeds is not None:
        from globex_jax.config import ConfigError
        from globex_jax.run import parse_seeds

        try:
            keep = set(parse_seeds(args.seeds))
        except ConfigError as e:
            raise ReportError(str(e)) from None
        runs = [r for r in runs if r.seed in keep]
        if not runs:
            raise ReportError(f"seeds: no run of {', '.join(args.run_dirs)} has seed {args.seeds}")
    cut_notes: list[str] = []
    if args.epochs is not None:
        runs, cut_notes = cut_at_epoch(runs, args.epochs)
    vary = [f.strip() for item in args.vary for f in item.split(",") if f.strip()]
    groups = group_runs(runs, vary, args.allow_commit_mismatch)
    summary, notes = summarize(groups, args.baseline, args.bootstrap_reps)
    notes = cut_notes + notes
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        raise ReportError(f"out: cannot make the directory {args.out} ({e.strerror})") from None
    drawn = figures.learning_curves(groups, os.path.join(args.out, "fig5_curves"))
    success = figures.success_curves(groups, os.path.join(args.out, "fig5_success_rate"))
    drawn += success
    if args.epochs is None:
        fig4, fig4_notes = figures.embedding_figures(groups, args.out)
    else:
        fig4, fig4_notes = [], [f"no Fig. 4: cut at epoch {args.epochs}, and the embeddings are of the runs' end"]
    ablations = figures.ablation_figures(groups, args.out)
    drawn += [p for f in fig4 for p in f.paths] + [p for ab in ablations for p in ab.paths]
    md = os.path.join(args.out, "table.md")
    with open(md, "w") as f:
        success_md = ["- Fig. 5's success_rate (envs with a success flag): `fig5_success_rate.png`"] if success else []
        f.write(table_md(summary, notes + fig4_notes, args.baseline, args.bootstrap_reps, command,
                         success_md + figures_md(args.out, fig4, ablations)))
    path = os.path.join(args.out, "table.csv")
    fields, rows = table_rows(summary)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    return [md, path] + drawn, fig4_notes


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        written, notes = report(args, ["python", "-m", "experiments.report", *argv])
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(written))
    for n in notes:
        print(f"note: {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

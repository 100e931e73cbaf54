"""Learning parity: is a faster setting detectably worse than the reference one, paired over seeds?

    python -m experiments.parity BASE_DIR NEW_DIR --field FIELD[,FIELD...] [--epochs N] [--metric adapt_return]
        [--alpha 0.1] [--margin 0.05] [--allow-commit-mismatch] [--out DIR]

BASE_DIR and NEW_DIR are run directories of `experiments.train` with the same env, algorithm, preset and seeds, whose
configs differ only in the named fields (for example `matmul_precision` or `compute_dtype`); `epochs` may differ too
when --epochs is given, so that a longer reference run can be cut at the new run's length. For each seed, the final
performance is the mean of `--metric` over the last 10 evaluations up to epoch N (the last epoch both reached, if
--epochs is not given). The new setting passes ("not detectably worse") when both hold:
- the one-sided paired t-test of H1 "new < base" over seeds (`scipy.stats.ttest_rel`, alternative='less') has
  p > alpha (default 0.1);
- the mean paired difference new - base is no lower than -margin x |mean of base| (default 5%).
It prints and, with --out, writes parity.md and parity.json: each seed's pair and difference, the mean difference
with its Student-t 95% CI, the test and the verdict.

Reads only the run directories' files. Exit status: 0 not detectably worse; 1 worse (either condition fails);
2 bad input (a missing directory, seeds that do not pair, configs that differ elsewhere, too few evaluations), with
one line on stderr naming the problem.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from experiments import stats
from experiments.rundirs import NOT_COMPARED, ReportError, Run, load_run_dir

ALPHA = 0.1
MARGIN = 0.05
IDENTITY = ("env", "algo")


def _side(run_dir: str, metric: str) -> dict[int, Run]:
    runs = load_run_dir(run_dir)
    if any(r.swept for r in runs):
        raise ReportError(f"sweep: {run_dir} is a sweep; parity compares one setting per directory")
    if not all(all(metric in row for row in r.rows) for r in runs):
        raise ReportError(f"metric: {run_dir} has metrics rows without {metric!r}")
    return {r.seed: r for r in runs}


def _check(base: Run, new: Run, fields: set[str], cut: bool, allow_commit_mismatch: bool) -> None:
    if base.preset != new.preset:
        raise ReportError(f"preset: {base.where()} has {base.preset!r} and {new.where()} has {new.preset!r}")
    allowed = set(fields) | set(NOT_COMPARED) | ({"epochs"} if cut else set())
    for field in sorted(set(base.config) | set(new.config)):
        if field in allowed or base.config.get(field) == new.config.get(field):
            continue
        hint = ("; pass --epochs N to compare both at epoch N" if field == "epochs"
                else "; name it with --field if it is part of the compared setting")
        raise ReportError(f"{field}: {base.where()} has {base.config.get(field)!r} and {new.where()} has "
                          f"{new.config.get(field)!r}, but the two sides may differ only in "
                          f"{', '.join(sorted(fields))}{hint}")
    if not any(base.config.get(f) != new.config.get(f) for f in fields):
        raise ReportError(f"field: {base.dir} and {new.dir} have the same {', '.join(sorted(fields))}: "
                          "nothing is compared")
    commits = [r.git.get("commit") if r.git else None for r in (base, new)]
    if None not in commits and commits[0] != commits[1] and not allow_commit_mismatch:
        raise ReportError(f"git: {base.dir} was made at {commits[0]} and {new.dir} at {commits[1]}; pass "
                          "--allow-commit-mismatch to compare them anyway")


def _final(run: Run, metric: str, epoch: int) -> float:
    values = [row[metric] for row in run.rows if row["epoch"] <= epoch]
    if len(values) < stats.LAST_EVALUATIONS:
        raise ReportError(f"epochs: {run.where()} has {len(values)} evaluations up to epoch {epoch}; final "
                          f"performance needs {stats.LAST_EVALUATIONS}")
    return stats.final_performance(values)


def parity(base_dir: str, new_dir: str, fields: list[str], epochs: int | None = None, metric: str = "adapt_return",
           alpha: float = ALPHA, margin: float = MARGIN, allow_commit_mismatch: bool = False) -> dict:
    """The comparison as a JSON-ready dict (see the module's docstring)."""
    if not fields:
        raise ReportError("field: name the compared config fields, e.g. --field matmul_precision")
    if not 0 < alpha < 1:
        raise ReportError(f"alpha: must be in (0, 1), got {alpha}")
    if not margin >= 0:
        raise ReportError(f"margin: must be >= 0, got {margin}")
    if epochs is not None and epochs < 1:
        raise ReportError(f"epochs: must be positive, got {epochs}")
    base, new = _side(base_dir, metric), _side(new_dir, metric)
    if set(base) != set(new):
        raise ReportError(f"seeds: {base_dir} has seeds {sorted(base)} and {new_dir} has {sorted(new)}; a paired "
                          "comparison needs the same seeds on both sides")
    seeds = sorted(base)
    if len(seeds) < 2:
        raise ReportError(f"seeds: {len(seeds)} seed; a paired test needs at least 2")
    for s in seeds:
        _check(base[s], new[s], set(fields), epochs is not None, allow_commit_mismatch)
    reached = min(r.rows[-1]["epoch"] for side in (base, new) for r in side.values())
    if epochs is None:
        epochs = reached
    elif epochs > reached:
        raise ReportError(f"epochs: asked for epoch {epochs}, but a run ends at epoch {reached}")
    b = np.array([_final(base[s], metric, epochs) for s in seeds])
    n = np.array([_final(new[s], metric, epochs) for s in seeds])
    d = n - b
    ci = stats.mean_ci(d)
    mean_d = ci.estimate
    test = stats.paired_test(b, n)  # H1 base > new, i.e. "new < base"; its t is of base - new
    if test.p is None:  # the paired differences are all equal: worse exactly when they are negative
        p, t = (1.0 if mean_d >= 0 else 0.0), None
    else:
        p, t = test.p, -test.statistic
    base_mean = float(np.mean(b))
    floor = -margin * abs(base_mean)
    ok_test, ok_margin = p > alpha, mean_d >= floor
    setting = {side: {f: r.config.get(f) for f in fields}
               for side, r in (("base", base[seeds[0]]), ("new", new[seeds[0]]))}
    return dict(
        env=base[seeds[0]].env, algo=base[seeds[0]].algo, preset=base[seeds[0]].preset, metric=metric,
        epoch=epochs, fields=list(fields), setting=setting, base_dir=base_dir, new_dir=new_dir,
        seeds=seeds, base=b.tolist(), new=n.tolist(), difference=d.tolist(),
        mean_base=base_mean, mean_new=float(np.mean(n)), mean_difference=mean_d,
        difference_ci=[ci.low, ci.high], relative_difference=mean_d / abs(base_mean) if base_mean else None,
        t=t, p=p, alpha=alpha, margin=margin, margin_floor=floor, test_passes=ok_test, margin_passes=ok_margin,
        verdict="not detectably worse" if ok_test and ok_margin else "worse",
    )


def _setting(d: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in d.items())


def markdown(r: dict) -> str:
    base, new = _setting(r["setting"]["base"]), _setting(r["setting"]["new"])
    lines = [
        f"# Parity: {new} against {base}",
        "",
        f"{r['algo']} on {r['env']} ({r['preset']} preset), {len(r['seeds'])} seeds; final performance = mean "
        f"{r['metric']} over the last {stats.LAST_EVALUATIONS} evaluations up to epoch {r['epoch']}.",
        f"Base: `{r['base_dir']}`. New: `{r['new_dir']}`.",
        "",
        f"| seed | {base} | {new} | new - base |",
        "|---|---|---|---|",
        *(f"| {s} | {b:.2f} | {n:.2f} | {d:+.2f} |" for s, b, n, d in zip(r["seeds"], r["base"], r["new"],
                                                                          r["difference"])),
        f"| mean | {r['mean_base']:.2f} | {r['mean_new']:.2f} | {r['mean_difference']:+.2f} "
        f"(95% CI {r['difference_ci'][0]:+.2f} to {r['difference_ci'][1]:+.2f}) |",
        "",
        f"- One-sided paired t-test of new < base: "
        + (f"t = {r['t']:.3f}, " if r["t"] is not None else "the differences are all equal, ")
        + f"p = {r['p']:.3f} ({'>' if r['test_passes'] else '<='} {r['alpha']:g}).",
        f"- Mean difference {r['mean_difference']:+.2f} against the floor {r['margin_floor']:+.2f} "
        f"({r['margin']:.0%} of |base mean|): {'within' if r['margin_passes'] else 'below'}.",
        f"- Verdict: **{r['verdict']}**.",
        "",
    ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.parity", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("base_dir", metavar="BASE_DIR", help="the reference run directory (e.g. matmul_precision=highest)")
    p.add_argument("new_dir", metavar="NEW_DIR", help="the run directory of the setting under test")
    p.add_argument("--field", action="append", default=[], metavar="FIELD[,FIELD...]",
                   help="config fields that make up the compared setting; repeatable")
    p.add_argument("--epochs", type=int, default=None, help="compare at this epoch (default: the last both reached)")
    p.add_argument("--metric", default="adapt_return", help="the metrics column compared; default adapt_return")
    p.add_argument("--alpha", type=float, default=ALPHA, help=f"the test's threshold on p; default {ALPHA}")
    p.add_argument("--margin", type=float, default=MARGIN,
                   help=f"the largest allowed mean drop, as a fraction of |base mean|; default {MARGIN}")
    p.add_argument("--allow-commit-mismatch", action="store_true", help="compare runs made at different commits")
    p.add_argument("--out", default=None, help="directory for parity.md and parity.json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    fields = [f.strip() for item in args.field for f in item.split(",") if f.strip()]
    try:
        result = parity(args.base_dir, args.new_dir, fields, args.epochs, args.metric, args.alpha, args.margin,
                        args.allow_commit_mismatch)
        md = markdown(result)
        if args.out:
            try:
                os.makedirs(args.out, exist_ok=True)
            except OSError as e:
                raise ReportError(f"out: cannot make the directory {args.out} ({e.strerror})") from None
            with open(os.path.join(args.out, "parity.md"), "w") as f:
                f.write(md)
            with open(os.path.join(args.out, "parity.json"), "w") as f:
                json.dump(result, f, indent=1)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(md)
    return 0 if result["verdict"] == "not detectably worse" else 1


if __name__ == "__main__":
    sys.exit(main())

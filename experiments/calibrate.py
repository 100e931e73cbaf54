"""Choose a weight on calibration seeds, then compare algorithms at their chosen weights on other seeds.

    python -m experiments.calibrate RUN_DIR... --out results/NAME --field beta_g
        [--calibration-seeds 100,101,102] [--seeds 0,1,2,3,4] [--metric adapt_return] [--baseline pearl]

The run directories hold, per env and algorithm, runs over seeds crossed with values of the swept --field (for
GLOBEX typically `--sweep beta_g,beta_l=...`, tied, for PEARL `--sweep beta_g=...`). For every (env, algorithm)
the value with the best mean --metric final performance (the mean over a run's last 10 evaluations) over the
--calibration-seeds is chosen; the comparison then reads only the --seeds at each algorithm's chosen value, so the
choice never sees the seeds it is judged on. Each other algorithm is tested against the --baseline over those
seeds: one-sided paired t-test by seed (scipy; H1: the algorithm's final performance is higher), with the mean and
Student-t 95% interval of each, for every protocol the runs report (`adapt_return`, the reset protocol, and
`adapt_return_chain` where the runs used eval_belief=chain).

Writes to --out: calibration.md and calibration.csv (every value's mean over the calibration seeds, the chosen
ones marked), comparison.md and comparison.csv, and chosen.json ({env: {algo: value}}). Reads only the run
directories' files. Exit status: 0 written; 2 bad input (a missing seed or value, a field that is not swept), with
one line on stderr naming the problem.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys

from experiments import stats
from experiments.rundirs import ROW_METRICS, ReportError, Run, load_run_dir
from globex_jax.config import ConfigError
from globex_jax.run import parse_seeds


def _by(runs: list[Run], field: str) -> dict[tuple[str, str], dict[float, dict[int, Run]]]:
    """{(env, algo): {field value: {seed: run}}}."""
    out: dict[tuple[str, str], dict[float, dict[int, Run]]] = {}
    for r in runs:
        if field not in r.swept:
            raise ReportError(f"field: {field!r} is not swept in {r.dir}; its runs have no weight to choose "
                              f"(swept: {', '.join(sorted(r.swept)) or 'nothing'})")
        seeds = out.setdefault((r.env, r.algo), {}).setdefault(float(r.swept[field]), {})
        if r.seed in seeds:
            raise ReportError(f"seeds: seed {r.seed} at {field}={r.swept[field]:g} of {r.env}/{r.algo} appears "
                              f"twice, in {seeds[r.seed].dir} and {r.dir}")
        seeds[r.seed] = r
    return out


def _values(seeds: dict[int, Run], wanted: list[int], metric: str, what: str) -> dict[int, float]:
    missing = [s for s in wanted if s not in seeds]
    if missing:
        raise ReportError(f"seeds: {what} has no run of seed(s) {', '.join(map(str, missing))}")
    lacking = [s for s in wanted if metric not in seeds[s].scalars]
    if lacking:
        raise ReportError(f"metric: {what} has no {metric} for seed(s) {', '.join(map(str, lacking))}")
    return {s: seeds[s].scalars[metric] for s in wanted}


def _epochs(seeds: dict[int, Run], wanted: list[int]) -> str:
    ends = sorted({seeds[s].rows[-1]["epoch"] for s in wanted})
    return "/".join(map(str, ends))


def _fmt(iv: stats.Interval) -> str:
    if iv.low is None:
        return f"{iv.estimate:.2f}"
    return f"{iv.estimate:.2f} ± {(iv.high - iv.low) / 2:.2f}"


def calibrate(runs: list[Run], field: str, calib: list[int], seeds: list[int], metric: str, baseline: str):
    """(calibration rows, chosen {env: {algo: value}}, comparison rows)."""
    table = _by(runs, field)
    calib_rows, chosen = [], {}
    for (env, algo), values in sorted(table.items()):
        means = {}
        for v, by_seed in sorted(values.items()):
            vals = _values(by_seed, calib, metric, f"{env}/{algo} at {field}={v:g}")
            means[v] = stats.mean_ci(list(vals.values()))
            calib_rows.append(dict(env=env, algo=algo, value=v, seeds=",".join(map(str, calib)),
                                   epochs=_epochs(by_seed, calib), mean=means[v].estimate,
                                   per_seed=" ".join(f"{vals[s]:.2f}" for s in calib)))
        best = max(means, key=lambda v: (means[v].estimate, -v))
        chosen.setdefault(env, {})[algo] = best
        for row in calib_rows:
            if row["env"] == env and row["algo"] == algo:
                row["chosen"] = row["value"] == best
    comparison = []
    for env, algos in sorted(chosen.items()):
        if baseline not in algos:
            raise ReportError(f"baseline: no {baseline} runs of {env}")
        base_runs = table[(env, baseline)][algos[baseline]]
        metrics = [m for m in ROW_METRICS if all(m in base_runs[s].scalars for s in seeds if s in base_runs)]
        for algo, v in sorted(algos.items()):
            mine = table[(env, algo)][v]
            for m in metrics:
                a = _values(mine, seeds, m, f"{env}/{algo} at {field}={v:g}")
                iv = stats.mean_ci(list(a.values()))
                row = dict(env=env, algo=algo, value=v, metric=m, seeds=",".join(map(str, seeds)),
                           epochs=_epochs(mine, seeds), mean_ci=_fmt(iv), mean=iv.estimate, baseline=baseline,
                           baseline_value=algos[baseline], difference="", t="", p="", d_z="")
                if algo != baseline:
                    b = _values(base_runs, seeds, m, f"{env}/{baseline} at {field}={algos[baseline]:g}")
                    t = stats.compare(a, b)
                    row.update(difference=round(t.difference, 4),
                               t="" if t.statistic is None else round(t.statistic, 3),
                               p="" if t.p is None else round(t.p, 4),
                               d_z="" if t.effect is None else round(t.effect, 3))
                comparison.append(row)
    return calib_rows, chosen, comparison


def _write_csv(path: str, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def write(out: str, field: str, metric: str, calib_rows, chosen, comparison, command: list[str]) -> list[str]:
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise ReportError(f"out: cannot make the directory {out} ({e.strerror})") from None
    paths = [os.path.join(out, n) for n in ("calibration.md", "calibration.csv", "comparison.md",
                                           "comparison.csv", "chosen.json")]
    with open(paths[0], "w") as f:
        f.write(f"# Calibration of {field}\n\n`{' '.join(command)}`\n\n"
                f"Final performance ({metric}, the mean of each run's last 10 evaluations), mean over the "
                "calibration seeds; the chosen value in bold.\n\n"
                f"| env | algo | {field} | seeds | epochs | mean | per seed |\n|---|---|---|---|---|---|---|\n")
        for r in calib_rows:
            mean = f"**{r['mean']:.2f}**" if r["chosen"] else f"{r['mean']:.2f}"
            f.write(f"| {r['env']} | {r['algo']} | {r['value']:g} | {r['seeds']} | {r['epochs']} | {mean} | "
                    f"{r['per_seed']} |\n")
    _write_csv(paths[1], calib_rows)
    with open(paths[2], "w") as f:
        f.write(f"# Comparison at the chosen {field}\n\n`{' '.join(command)}`\n\n"
                "Final performance (the mean of each run's last 10 evaluations) as mean ± half-width of the "
                "Student-t 95% interval over seeds; one-sided paired t-test by seed against the baseline "
                "(H1: higher), with Cohen's d_z. `adapt_return` is the reset protocol, `adapt_return_chain` the "
                "chained one.\n\n"
                f"| env | metric | algo | {field} | seeds | epochs | final performance | difference | t | p | d_z |\n"
                "|---|---|---|---|---|---|---|---|---|---|---|\n")
        for r in sorted(comparison, key=lambda r: (r["env"], r["metric"], r["algo"] == r["baseline"], r["algo"])):
            f.write(f"| {r['env']} | {r['metric']} | {r['algo']} | {r['value']:g} | {r['seeds']} | {r['epochs']} | "
                    f"{r['mean_ci']} | {r['difference']} | {r['t']} | {r['p']} | {r['d_z']} |\n")
    _write_csv(paths[3], comparison)
    with open(paths[4], "w") as f:
        json.dump(chosen, f, indent=1, sort_keys=True)
    return paths


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.calibrate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories written by experiments.train")
    p.add_argument("--out", required=True, help="output directory, e.g. results/NAME")
    p.add_argument("--field", required=True, help="the swept config field whose value is chosen, e.g. beta_g")
    p.add_argument("--calibration-seeds", default="100,101,102",
                   help="seeds the value is chosen on; default 100,101,102")
    p.add_argument("--seeds", default="0,1,2,3,4", help="seeds the comparison reads; default 0,1,2,3,4")
    p.add_argument("--metric", default="adapt_return", choices=ROW_METRICS,
                   help="the final performance the value is chosen by; default adapt_return (the reset protocol)")
    p.add_argument("--baseline", default="pearl", help="the algorithm the others are tested against; default pearl")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        calib, seeds = parse_seeds(args.calibration_seeds), parse_seeds(args.seeds)
        if set(calib) & set(seeds):
            raise ReportError(f"seeds: the calibration seeds and the compared seeds share "
                              f"{', '.join(map(str, sorted(set(calib) & set(seeds))))}; the choice must not see "
                              "the seeds it is judged on")
        runs = [run for d in args.run_dirs for run in load_run_dir(d)]
        rows, chosen, comparison = calibrate(runs, args.field, calib, seeds, args.metric, args.baseline)
        paths = write(args.out, args.field, args.metric, rows, chosen, comparison,
                      ["python", "-m", "experiments.calibrate", *argv])
    except (ReportError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(paths))
    for env, algos in chosen.items():
        print(f"{env}: " + ", ".join(f"{a} {args.field}={v:g}" for a, v in sorted(algos.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())

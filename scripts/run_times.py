"""Epoch times and per-seed final performance of one run directory (for BENCHMARKS.md).

    python scripts/run_times.py RUN_DIR [--checkpoint-every N] [--epoch E]

An epoch's time is the difference of consecutive rows' `wall_s`; the epochs that follow a checkpoint (every N
epochs) are reported apart, and the median of the others is given overall and by quarter of the run. The final
performance of a seed is the reports' own (`experiments.rundirs`: the mean `adapt_return` of the last 10
evaluations), up to epoch E (default: the last).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys

from experiments.rundirs import ReportError, cut_at_epoch, load_run_dir


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--checkpoint-every", type=int, default=0, help="the run's checkpoint_every (0: none apart)")
    p.add_argument("--epoch", type=int, default=None, help="final performance up to this epoch (default: last)")
    args = p.parse_args(argv)
    try:
        runs = load_run_dir(args.run_dir)
        if args.epoch is not None:
            runs, _ = cut_at_epoch(runs, args.epoch)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    wall = {r["epoch"]: r["wall_s"] for r in runs[0].rows}  # one clock for the vmapped seeds
    epochs = sorted(wall)
    dt = {e: wall[e] - wall[prev] for prev, e in itertools.pairwise(epochs)}
    every = args.checkpoint_every
    after = sorted(e for e in dt if every and (e - 1) % every == 0)
    plain = {e: v for e, v in dt.items() if e not in after}
    print(f"epochs {epochs[0]}-{epochs[-1]}; wall_s at the first row {wall[epochs[0]]:.1f}, at the last "
          f"{wall[epochs[-1]]:.1f}")
    if plain:
        print(f"median epoch {statistics.median(plain.values()):.3f} s over {len(plain)} epochs (not after a "
              "checkpoint)")
        keys = sorted(plain)
        q = -(-len(keys) // 4)
        for i in range(4):
            part = keys[i * q:(i + 1) * q]
            if part:
                print(f"  epochs {part[0]}-{part[-1]}: median {statistics.median(plain[e] for e in part):.3f} s")
    if after:
        print("epochs after a checkpoint:", ", ".join(f"{e}: {dt[e]:.2f} s" for e in after))
    finals = [run.scalars["adapt_return"] for run in runs]
    for run, final in zip(runs, finals, strict=True):
        print(f"seed {run.seed}: final performance up to epoch {run.rows[-1]['epoch']} {final:.2f}")
    print(f"mean over {len(finals)} seeds {statistics.mean(finals):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

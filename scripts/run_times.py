"""Epoch times and per-seed final performance of one run directory, from its metrics.jsonl (for BENCHMARKS.md).

    python scripts/run_times.py RUN_DIR [--checkpoint-every N] [--epoch E]

An epoch's time is the difference of consecutive rows' `wall_s`; the epochs that follow a checkpoint (every N
epochs) are reported apart, and the median of the others is given overall and by quarter of the run. The final
performance of a seed is the mean `adapt_return` of its last 10 evaluations up to epoch E (default: the last).
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--checkpoint-every", type=int, default=0, help="the run's checkpoint_every (0: none apart)")
    p.add_argument("--epoch", type=int, default=None, help="final performance up to this epoch (default: last)")
    args = p.parse_args(argv)
    try:
        with open(f"{args.run_dir}/metrics.jsonl") as f:
            rows = [json.loads(line) for line in f if line.strip()]
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not rows:
        print(f"error: {args.run_dir}/metrics.jsonl has no rows", file=sys.stderr)
        return 2
    wall = {r["epoch"]: r["wall_s"] for r in rows}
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
            part = [plain[e] for e in keys[i * q:(i + 1) * q]]
            if part:
                print(f"  epochs {keys[i * q]}-{keys[min(len(keys), (i + 1) * q) - 1]}: median "
                      f"{statistics.median(part):.3f} s")
    if after:
        print("epochs after a checkpoint:", ", ".join(f"{e}: {dt[e]:.2f} s" for e in after))
    last = args.epoch if args.epoch is not None else epochs[-1]
    finals = []
    for seed in sorted({r["seed"] for r in rows}):
        values = [r["adapt_return"] for r in rows if r["seed"] == seed and r["epoch"] <= last]
        finals.append(sum(values[-10:]) / len(values[-10:]))
        print(f"seed {seed}: final performance (last {len(values[-10:])} evaluations up to epoch {last}) "
              f"{finals[-1]:.2f}")
    print(f"mean over {len(finals)} seeds {sum(finals) / len(finals):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

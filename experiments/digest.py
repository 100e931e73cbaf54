"""The SHA-256 of a run's whole training state after some epochs: a bit-for-bit check of a change that must not
alter results (a speed change, a refactor).

    python -m experiments.digest --env cheetah-vel --preset tiny --seeds 0,1 --epochs 2 [--algo globex]
        [--set FIELD=VALUE ...]

Builds the runs as `experiments.train` does (the same flags and validation; nothing is written), runs init and
the epochs in this process, and prints each epoch's `adapt_return` per run and the digest of the state: every leaf
of every run's state, its bytes in tree order. Run it at two commits on one machine (a `git worktree` of the
other, with PYTHONPATH pointing at it): the same digest means the same state bit for bit. Exit status 0, or 2 on
bad input with one line on stderr.
"""

from __future__ import annotations

import argparse
import hashlib
import sys

import numpy as np


def digest(tree) -> str:
    import jax

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        a = np.asarray(jax.device_get(leaf))
        h.update(str((a.dtype, a.shape)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.digest", description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True)
    p.add_argument("--algo", default="globex")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seeds", default="0")
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE")
    args = p.parse_args(argv)

    from experiments.train import build_parser, setup
    from globex_jax.config import ConfigError

    if args.epochs < 1:
        print("error: epochs: expected a positive number of epochs", file=sys.stderr)
        return 2
    train_args = ["--env", args.env, "--algo", args.algo, "--preset", args.preset, "--seeds", args.seeds,
                  "--epochs", str(args.epochs), "--out", "(none)"]
    for s in args.sets:
        train_args += ["--set", s]
    try:
        exp, _, _ = setup(build_parser().parse_args(train_args))
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    states = exp.init_state()
    for epoch in range(args.epochs):
        states, metrics = exp.epoch(states, epoch)
        returns = " ".join(f"{x:.6f}" for x in np.asarray(metrics["adapt_return"]).reshape(-1))
        print(f"epoch {epoch + 1}: adapt_return per run {returns}")
    print(f"state sha256 {digest(states)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

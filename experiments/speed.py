"""Throughput benchmarks.

`python -m experiments.speed envs`: for each MJX meta-task environment and
batch size, env steps per second and milliseconds per sequential control step
of our own `env.step` (vmapped over a batch of tasks and states, random actions
inside `lax.scan`), next to two references on the same robot:
- the floor: `n_frames` raw `mjx.step` calls on the same `mjx.Model` (the
  task's model for rand-params) with the same solver options;
- brax's own MJX environment (`brax.envs.get_environment(NAME, backend='mjx')`),
  with its own frame count and solver options.

Compilation is excluded: every timed program is compiled ahead of time
(`jit(...).lower(...).compile()`) and run once before the clock starts, so a
timed call cannot recompile. brax's step returns a state of another type than
its reset, so its carry is first put through one step outside the scan. The table is printed and appended to
BENCHMARKS.md with the machine, library versions, command and git commit.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

# robot of each env: (brax env name, floor key)
MJX_ENVS = {
    "cheetah-vel": "halfcheetah",
    "cheetah-dir": "halfcheetah",
    "cheetah-vel-sparse": "halfcheetah",
    "ant-dir": "ant",
    "humanoid-dir": "humanoid",
    "hopper-rand-params": "hopper",
    "walker-rand-params": "walker2d",
}
DEFAULT_OUT = "BENCHMARKS.md"


class Program:
    """`steps` sequential calls of step(carry, key) -> carry inside one lax.scan, compiled and warm.

    init(key) -> carry builds the batched carry. With `settle`, one step runs outside the
    scan first, so a step whose output type differs from init's (brax's) still scans; ours
    keeps reset's type, which the tests check. A sample chains as many scans as last at
    least `min_sample_s`; `best_ms` keeps the fastest sample per control step.
    """

    def __init__(self, init, step, batch, steps, key, settle=False, min_sample_s=0.2):
        self.batch, self.steps = batch, steps
        k_init, k_first, self._key = jax.random.split(key, 3)
        carry = jax.jit((lambda k: step(init(k), k_first)) if settle else init)(k_init)

        def run(carry, key):
            return jax.lax.scan(lambda c, k: (step(c, k), None), carry, jax.random.split(key, steps))[0]

        # compiled ahead of time: a timed call cannot compile again
        self._run = jax.jit(run).lower(carry, self._key).compile()
        start = time.perf_counter()
        self._carry = jax.block_until_ready(self._run(carry, self._key))  # first execution: allocations
        self._chain = max(1, int(np.ceil(min_sample_s / max(time.perf_counter() - start, 1e-6))))
        self._samples = 0
        self.best_ms = float("inf")

    def sample(self) -> None:
        # keys made before the clock starts: no eager op (and no compile) inside the timing
        keys = np.asarray(jax.random.split(jax.random.fold_in(self._key, self._samples), self._chain))
        self._samples += 1
        start = time.perf_counter()
        for k in keys:
            self._carry = self._run(self._carry, k)
        jax.block_until_ready(self._carry)
        self.best_ms = min(self.best_ms, 1e3 * (time.perf_counter() - start) / (self._chain * self.steps))

    @property
    def steps_per_s(self) -> float:
        return self.batch / (self.best_ms / 1e3)


def _bank(env, batch: int, key):
    """`batch` tasks, cycling through a bank (the fixed tasks, or up to 64 sampled ones)."""
    from envs.base import take_task

    # rand-params builds every model on the host, so larger batches reuse 64 of them
    bank = env.fixed_bank() if env.fixed_tasks else env.sample_tasks(key, min(batch, 64))
    return take_task(bank, jnp.arange(batch) % jax.tree.leaves(bank)[0].shape[0])


def bench_ours(env, batch, steps, key) -> Program:
    # the tasks ride in the carry, unchanged: as constants, 1024 rand-params models would bloat the program
    tasks = _bank(env, batch, key)

    def init(k):
        return jax.vmap(env.reset)(jax.random.split(k, batch), tasks), tasks

    def step(carry, k):
        state, tasks = carry
        action = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
        return jax.vmap(env.step)(state, action, tasks), tasks

    return Program(init, step, batch, steps, key)


def bench_floor(env, batch, steps, key) -> Program:
    tasks = _bank(env, batch, key)

    def init(k):
        return jax.vmap(env.reset)(jax.random.split(k, batch), tasks).physics, tasks

    def step(carry, k):
        data, tasks = carry
        ctrl = jax.vmap(env.ctrl)(jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0))
        return jax.vmap(lambda d, c, t: env.physics_step(env.task_model(t), d, c))(data, ctrl, tasks), tasks

    return Program(init, step, batch, steps, key)


def bench_brax(name, batch, steps, key) -> tuple[Program, int]:
    import brax.envs

    env = brax.envs.get_environment(name, backend="mjx")

    def init(k):
        return jax.vmap(env.reset)(jax.random.split(k, batch))

    def step(state, k):
        action = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
        return jax.vmap(env.step)(state, action)

    return Program(init, step, batch, steps, key, settle=True), int(env._n_frames)


def machine() -> str:
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        return f"{dev.device_kind} x{jax.device_count()} ({dev.platform})"
    model = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{model}, {os.cpu_count()} cores (cpu)"


def versions() -> str:
    import importlib.metadata as md

    pkgs = ["jax", "jaxlib", "mujoco", "mujoco-mjx", "brax"]
    return ", ".join(f"{p} {md.version(p)}" for p in pkgs)


def git_commit() -> str:
    """HEAD's short hash, with +dirty when tracked files have uncommitted changes."""

    def git(*cmd):
        return subprocess.run(["git", *cmd], capture_output=True, text=True, check=True).stdout.strip()

    try:
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return git("rev-parse", "--short", "HEAD") + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def parse_solver(text: str):
    from envs.mjx_base import DEFAULT_SOLVER, XML_SOLVER, SolverOptions

    if text == "default":
        return DEFAULT_SOLVER
    if text == "xml":
        return XML_SOLVER
    try:
        it, ls, damp = text.split(",")
        return SolverOptions(iterations=int(it), ls_iterations=int(ls), eulerdamp=bool(int(damp)))
    except ValueError:
        allowed = "default, xml or ITER,LS_ITER,EULERDAMP(0|1)"
        raise ValueError(f"--solver: expected {allowed}; got {text!r}") from None


def run_envs(args) -> int:
    from envs.registry import make_env

    names = [n for n in args.envs.split(",") if n]
    bad = [n for n in names if n not in MJX_ENVS]
    if bad:
        raise ValueError(f"--envs: unknown {', '.join(bad)}; allowed: {', '.join(MJX_ENVS)}")
    batches = [int(b) for b in args.batch_sizes.split(",")]
    if any(b < 1 for b in batches):
        raise ValueError(f"--batch-sizes: positive integers, got {args.batch_sizes!r}")
    solver = parse_solver(args.solver)
    steps = args.steps or (20 if args.quick else 100)
    repeats = args.repeats or (3 if args.quick else 5)
    key = jax.random.PRNGKey(0)

    header = (
        "| env | batch | ours ms/step | ours steps/s | floor ms/step | brax ms/step (frames) "
        "| ours/floor | ours/brax |"
    )
    rows = [header, "|" + "---|" * 8]
    floors, braxes = {}, {}
    print(header, flush=True)
    envs = {}
    for name in names:
        env = make_env(name)
        envs[name] = env if solver == env.solver else type(env)(solver=solver)
    for batch in batches:
        for name in names:
            env = envs[name]
            ours = bench_ours(env, batch, steps, key)
            floor_key = (MJX_ENVS[name], name.endswith("rand-params"), batch)
            if not args.no_floor and floor_key not in floors:
                floors[floor_key] = bench_floor(env, batch, steps, key)
            brax_key = (MJX_ENVS[name], batch)
            if not args.no_brax and brax_key not in braxes:
                braxes[brax_key] = bench_brax(MJX_ENVS[name], batch, steps, key)
            floor, (brax, frames) = floors.get(floor_key), braxes.get(brax_key, (None, 0))
            # interleaved samples, so a change in the machine's load hits all three alike
            for _ in range(repeats):
                for program in (ours, floor, brax):
                    if program is not None:
                        program.sample()
            row = "| {} | {} | {:.3f} | {:,.0f} | {} | {} | {} | {} |".format(
                name,
                batch,
                ours.best_ms,
                ours.steps_per_s,
                f"{floor.best_ms:.3f}" if floor else "-",
                f"{brax.best_ms:.3f} ({frames})" if brax else "-",
                f"{ours.best_ms / floor.best_ms:.2f}" if floor else "-",
                f"{ours.best_ms / brax.best_ms:.2f}" if brax else "-",
            )
            rows.append(row)
            print(row, flush=True)
        floors.clear()  # free this batch size's programs
        braxes.clear()

    command = "python -m experiments.speed " + " ".join(args.argv)
    frames = ", ".join(f"{n} {e.n_frames}" for n, e in envs.items())
    report = "\n".join(
        [
            f"## envs: {datetime.date.today().isoformat()}, {machine()}",
            "",
            f"- versions: {versions()}",
            f"- command: `{command}`: scans of {steps} control steps chained to >= 0.2 s a sample;"
            f" ours, floor and brax sampled in turn, best of {repeats} each",
            f"- git commit: {git_commit()}; solver: {solver}",
            f"- our frames per control step: {frames}",
            "",
            *rows,
            "",
        ]
    )
    if args.out:
        new = not os.path.exists(args.out)
        with open(args.out, "a") as f:
            if new:
                f.write(BENCHMARKS_HEADER)
            f.write("\n" + report)
        print(f"appended to {args.out}")
    return 0


BENCHMARKS_HEADER = """# Benchmarks

Throughput tables appended by `python -m experiments.speed`, newest last. Each
table names its machine, library versions, command and git commit. ms/step is
the wall time of one sequential control step of the whole batch; steps/s counts
env steps of all batch members.
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.speed", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("envs", help="MJX env throughput: ours, the raw mjx.step floor and brax's MJX envs")
    p.add_argument("--envs", default=",".join(MJX_ENVS), help="comma-separated env names")
    p.add_argument("--batch-sizes", default="1,64,1024", help="comma-separated batch sizes")
    p.add_argument("--steps", type=int, help="control steps per timed scan (default 100, quick 20)")
    p.add_argument("--repeats", type=int, help="timed samples, best kept (default 5, quick 3)")
    p.add_argument("--quick", action="store_true", help="fewer steps and repeats, for CPUs")
    p.add_argument(
        "--solver",
        default="default",
        help="our solver options: default, xml (brax's MJCF) or ITER,LS_ITER,EULERDAMP",
    )
    p.add_argument("--no-floor", action="store_true", help="skip the raw mjx.step floor")
    p.add_argument("--no-brax", action="store_true", help="skip brax's MJX environments")
    p.add_argument("--out", default=DEFAULT_OUT, help="markdown file the table is appended to ('' for none)")
    p.set_defaults(func=run_envs)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        return args.func(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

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
its reset, so its carry is first put through one step outside the scan. The table is printed with the machine,
library versions, command and git commit; `--out FILE` also appends it to FILE (nothing is written without it).

`python -m experiments.speed trainer`: for an env and preset, and for each count
in `--seeds` (that many seeds vmapped in one program, as `experiments.train`
runs them), the compile time of the fused epoch with the persistent compilation
cache off; the epoch's wall time, and its split into rollout / train from the
trainer's own phases (`Trainer.rollout`: the next epoch's collection, beside the
epoch's evaluation on an evaluation epoch, two passes of one batch of episodes;
`Trainer.write` + `Trainer.train`) jitted and vmapped separately, all of epoch 0
(an evaluation epoch only with eval_every 1: the note says which); training steps per
second; the train phase's matmul FLOP/s, its matmuls counted on its jaxpr
(`matmul_flops`: every dot_general after dead-code elimination, the same on
every backend; a while loop of dynamic trip count, MetaCURE's per-task oracle
rounds, is counted one trip a step, a lower bound that the notes name; XLA's
cost analysis is printed beside it, but on a GPU it misses the library and
Triton matmuls, and of a lowered module it can be empty), against two matmul
ceilings measured in
the same process at the run's matmul_precision and compute_dtype (bfloat16
inputs and result where compute_dtype is bfloat16): an N^3 matmul, and the
step's own widest shape, e.g. [seeds, 4096, 300] x [seeds, 300, 300] (320 with pad_hidden_to=64); the
train step's HBM bytes (all seeds, one gradient step), achieved GB/s over the
measured step time (train s / grad_steps_per_epoch) and the fraction of an HBM
bandwidth (`--hbm-gbs`; 3350 GB/s, an H100's, by default, 4800 on an H200, none
on a CPU). The bytes come from XLA's "bytes accessed" of the compiled train
phase where it gives a step's figure (it counts every trip of the step loop: the
figure over grad_steps_per_epoch), else from `HloBytes`: in the optimised HLO
(`Compiled.as_text()`), the body of the while loop that runs the steps, the byte
sizes of every top-level instruction's operands and result (fusions, library
GEMMs, copies; parameters, tuples, get-tuple-element, constants and bitcasts
excluded; slices and in-place updates count the part they touch; inner loops
times their trip counts); both are printed and the table names the one used
(XLA's came back empty on the GPU, and on the CPU it counts a loop's body once).
Then the rollout's ms per sequential control step (rollout s over its 2 x H
steps: two passes of an episode scan, globex_jax/passes.py; MetaCURE's family:
pi_e's meta-episode of E x H steps, then pi's H, `rollout_figures`) against the raw
mjx.step floor (`bench_floor`, as in `speed envs`) at the rollout's batch:
seeds x B episodes side by side in a pass (`passes.layout`), and their ratio
(n/a for the pure-JAX point robots; `--no-floor` skips it); env steps collected
per second of rollout (its evaluation steps are not counted); peak device
memory; and the projected full run (init + compile + epochs x epoch time).

`python -m experiments.speed kernels`: the critic's MLP alone (`--seeds` vmapped, `--rows` a seed, 320-wide layers
by default), flax's layers (with and without `gemm_reductions`) against the fused Pallas kernels of
`fused_critics` at each `--launch` (rows a program x warps): each program's compile, forward and forward +
backward wall time (a loop of dependent calls compiled as one program), counted matmul TFLOP/s, HBM bytes by
the HLO count and GB/s, and the error of its output and gradients against float32 layers at highest.

`python -m experiments.speed checkpoint`: what a checkpoint costs a run, on the real TrainState of `--seeds`
seeds: for each `--staging`, the time save() holds the run up, the next epoch's time against the best epoch
without a save (`--no-epoch`: the saves alone), the save's time on its background thread and what is left of it
after the epoch.

Every subcommand only prints unless `--out FILE` names a markdown file to append its table to.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import compiler_options

# robot of each env: brax's env name where brax has the robot, else ours (the floor key either way)
MJX_ENVS = {
    "cheetah-vel": "halfcheetah",
    "cheetah-dir": "halfcheetah",
    "cheetah-vel-sparse": "halfcheetah",
    "ant-dir": "ant",
    "humanoid-dir": "humanoid",
    "hopper-rand-params": "hopper",
    "walker-rand-params": "walker2d",
    "reach": "sawyer-reach",
    "reach-sparse": "sawyer-reach",
    "reach-wall": "sawyer-reach-wall",
    "reach-wall-sparse": "sawyer-reach-wall",
}
# robots brax has no MJX env of: their rows leave the brax columns empty
NO_BRAX = {"sawyer-reach", "sawyer-reach-wall"}


class Program:
    """`steps` sequential calls of step(carry, key) -> carry inside one lax.scan, compiled and warm.

    init(key, *init_args) -> carry builds the batched carry; the task banks go in init_args, not closed over:
    as constants, XLA folds a deterministic reset at compile time (reach's vmapped reset at batch 16 did not
    compile in 400 s on a CPU, and compiles in 35 s as an argument). With `settle`, one step runs outside the
    scan first, so a step whose output type differs from init's (brax's) still scans; ours
    keeps reset's type, which the tests check. A sample chains as many scans as last at
    least `min_sample_s`; `best_ms` keeps the fastest sample per control step.
    """

    def __init__(self, init, step, batch, steps, key, settle=False, min_sample_s=0.2, compiler_options=None,
                 init_args=()):
        self.batch, self.steps = batch, steps
        k_init, k_first, self._key = jax.random.split(key, 3)
        opts = compiler_options or None
        first = (lambda k, *a: step(init(k, *a), k_first)) if settle else init
        carry = jax.jit(first, compiler_options=opts)(k_init, *init_args)

        def run(carry, key):
            return jax.lax.scan(lambda c, k: (step(c, k), None), carry, jax.random.split(key, steps))[0]

        # compiled ahead of time: a timed call cannot compile again
        self._run = jax.jit(run, compiler_options=opts).lower(carry, self._key).compile()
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

    def init(k, tasks):
        return jax.vmap(env.reset)(jax.random.split(k, batch), tasks), tasks

    def step(carry, k):
        state, tasks = carry
        action = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
        return jax.vmap(env.step)(state, action, tasks), tasks

    return Program(init, step, batch, steps, key, compiler_options=compiler_options(env), init_args=(tasks,))


def bench_floor(env, batch, steps, key) -> Program:
    tasks = _bank(env, batch, key)

    def init(k, tasks):
        return jax.vmap(env.reset)(jax.random.split(k, batch), tasks).physics, tasks

    def step(carry, k):
        data, tasks = carry
        ctrl = jax.vmap(env.ctrl)(jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0))
        return jax.vmap(lambda d, c, t: env.physics_step(env.task_model(t), d, c))(data, ctrl, tasks), tasks

    return Program(init, step, batch, steps, key, compiler_options=compiler_options(env), init_args=(tasks,))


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
    text = ", ".join(f"{p} {md.version(p)}" for p in pkgs)
    flags = os.environ.get("XLA_FLAGS", "").strip()
    return text + (f"; XLA_FLAGS `{flags}`" if flags else "")


def git_commit() -> str:
    """HEAD's short hash, with +dirty when tracked files have uncommitted changes.

    A copy of a checkout whose git metadata is not its own (a GPU machine's, scripts/gpu_stamp.sh) names its
    source commit in GLOBEX_SOURCE_COMMIT, which is reported instead, with what git says there beside it.
    """
    source = os.environ.get("GLOBEX_SOURCE_COMMIT", "").strip()
    if source:
        return f"{source} (GLOBEX_SOURCE_COMMIT; git here: {_git_head()})"
    return _git_head()


def provenance(args) -> list[str]:
    """A table's first two bullet lines: the package versions, and the command with its git commit."""
    command = "python -m experiments.speed " + " ".join(args.argv)
    return [f"- versions: {versions()}", f"- command: `{command}`; git commit: {git_commit()}"]


def _git_head() -> str:
    def git(*cmd):
        return subprocess.run(["git", *cmd], capture_output=True, text=True, check=True).stdout.strip()

    try:
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return git("rev-parse", "--short", "HEAD") + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def parse_solver(text: str):
    """None for 'default' (each env its own `default_solver`), else one SolverOptions for every env."""
    from envs.mjx_base import XML_SOLVER, SolverOptions

    if text == "default":
        return None
    if text == "xml":
        return XML_SOLVER
    try:
        it, ls, damp = text.split(",")
        return SolverOptions(iterations=int(it), ls_iterations=int(ls), eulerdamp=bool(int(damp)))
    except ValueError:
        allowed = "default, xml or ITER,LS_ITER,EULERDAMP(0|1)"
        raise ValueError(f"--solver: expected {allowed}; got {text!r}") from None


def solver_text(env) -> str:
    """The options an env runs on, as the MJCF resolves them: (iterations, line search, Euler damping)."""
    import mujoco

    o = env.mj_model.opt
    damp = "on" if not o.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP) else "off"
    return f"({o.iterations} it, {o.ls_iterations} ls, Euler damping {damp})"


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
        opts = env.solver if solver is None else solver
        if args.newton_loop != "while":
            opts = dataclasses.replace(opts, newton_loop=args.newton_loop)
        envs[name] = env if opts == env.solver else type(env)(solver=opts)
    for batch in batches:
        for name in names:
            env = envs[name]
            ours = bench_ours(env, batch, steps, key)
            floor_key = (MJX_ENVS[name], name.endswith("rand-params"), batch)
            if not args.no_floor and floor_key not in floors:
                floors[floor_key] = bench_floor(env, batch, steps, key)
            brax_key = (MJX_ENVS[name], batch)
            if not args.no_brax and MJX_ENVS[name] not in NO_BRAX and brax_key not in braxes:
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

    frames = ", ".join(f"{n} {e.n_frames}" for n, e in envs.items())
    command = "python -m experiments.speed " + " ".join(args.argv)
    lines = [
        f"- versions: {versions()}",
        f"- command: `{command}`: scans of {steps} control steps chained to >= 0.2 s a sample;"
        f" ours, floor and brax sampled in turn, best of {repeats} each",
        (f"- git commit: {git_commit()}; solver: {'each env its default' if solver is None else solver}; Newton loop: "
         f"{args.newton_loop} (ours and the floor)"),
        "- solver options: " + "; ".join(f"{n} {solver_text(e)}" for n, e in envs.items()),
        f"- our frames per control step: {frames}",
    ]
    _report(f"envs: {datetime.date.today().isoformat()}, {machine()}", lines, rows, args.out)
    return 0


BENCHMARKS_HEADER = """# Benchmarks

Throughput tables appended by `python -m experiments.speed`, newest last. Each
table names its machine, library versions, command and git commit. ms/step is
the wall time of one sequential control step of the whole batch; steps/s counts
env steps of all batch members.
"""


def _report(title: str, lines: list[str], rows: list[str], out: str, echo: bool = True) -> None:
    """Print `## title` and its bullet lines (the table's rows were printed as they came) unless `echo` is off,
    and append the title, lines and table to `out` (created with BENCHMARKS_HEADER if new) if it is set."""
    if echo:
        print("\n".join(["", f"## {title}", "", *lines]), flush=True)
    if not out:
        return
    report = "\n".join([f"## {title}", "", *lines, "", *rows, ""])
    new = not os.path.exists(out)
    with open(out, "a") as f:
        if new:
            f.write(BENCHMARKS_HEADER)
        f.write("\n" + report)
    print(f"appended to {out}")


# ------------------------------------------------------------------ trainer


def xla_cost(stage, key: str = "flops") -> float:
    """XLA's cost-analysis figure `key` ("flops", "bytes accessed") of a `jax.stages.Lowered` (the HLO as
    traced, before the backend's optimisation) or `Compiled` (as optimised for the backend); 0 where the
    analysis is empty or has no such figure."""
    try:
        ca = stage.cost_analysis()
    except (NotImplementedError, RuntimeError, ValueError):
        return 0.0
    if isinstance(ca, (list, tuple)):  # older jax: one dict per computation
        ca = ca[0] if ca else None
    return float(ca.get(key, 0.0) or 0.0) if ca else 0.0


def _flops(stage) -> float:
    """XLA's flop count of a `Lowered` or `Compiled` (xla_cost)."""
    return xla_cost(stage, "flops")


def flop_count(fn, *args, compiled: bool = False, key: str = "flops") -> float:
    """XLA's flop count (or another cost-analysis figure) of jit(fn) at args: of its lowered HLO, or of the
    program compiled for this backend."""
    lowered = jax.jit(fn).lower(*args)
    return xla_cost(lowered.compile() if compiled else lowered, key)


def _dot_flops(eqn) -> float:
    (_, rc), (_, rb) = eqn.params["dimension_numbers"]
    lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
    rhs_free = [d for i, d in enumerate(rhs) if i not in rc and i not in rb]
    return 2.0 * float(np.prod(lhs)) * float(np.prod(rhs_free))


def _jaxpr_matmul_flops(jaxpr, while_trips: float | None = None, loops: list | None = None) -> float:
    """Matmul flops of a (closed) jaxpr: every dot_general, 2 x batch x M x K x N, into every
    sub-jaxpr (jit, grad's transposes, custom_jvp/vjp), scan bodies times their length,
    the largest branch of a cond, a Pallas kernel's body times its grid steps. A while loop's trip count is not in the jaxpr (a fori_loop of static
    bounds is a scan): one with matmuls raises where while_trips is None, else counts its body and condition
    while_trips times, and is appended to `loops`."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    count = lambda j: _jaxpr_matmul_flops(j, while_trips, loops)  # noqa: E731
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += _dot_flops(eqn)
            continue
        if name == "while":
            inner = count(eqn.params["body_jaxpr"]) + count(eqn.params["cond_jaxpr"])
            if inner and while_trips is None:
                raise ValueError("matmul flop count: a while loop with matmuls has no static trip count "
                                 "(while_trips= counts it at a stated number of trips)")
            if inner:
                total += inner * while_trips
                if loops is not None:
                    loops.append(inner)
            continue
        if name == "cond":
            total += max(count(b) for b in eqn.params["branches"])
            continue
        if name == "pallas_call":  # a kernel's body runs once a grid step (fused_critics' kernels)
            grid = eqn.params["grid_mapping"].grid
            total += count(eqn.params["jaxpr"]) * float(np.prod(grid))
            continue
        subs = [v for v in eqn.params.values() if hasattr(v, "eqns") or hasattr(getattr(v, "jaxpr", None), "eqns")]
        inner = sum(count(v) for v in subs)
        total += inner * (eqn.params["length"] if name == "scan" else 1)
    return total


def matmul_flops(fn, *args, while_trips: float | None = None, loops: list | None = None) -> float:
    """Matmul flops of one call of fn(*args), counted on its jaxpr: the same on every backend.

    XLA's cost analysis is not: on a GPU the compiled program's matmuls are library calls and
    Triton fusions that it does not count in full, and a lowered module's analysis can be empty.
    A while loop of dynamic trip count (MetaCURE's per-task oracle rounds) raises, unless while_trips
    says how many trips to count; each such loop met (inside a scan, once per loop in the jaxpr) is
    appended to `loops` as its matmul flops per trip.
    """
    closed = jax.make_jaxpr(fn)(*args)
    jaxpr = closed.jaxpr
    try:  # drop what no output needs, as XLA will (jax's own dead-code pass; a private module)
        from jax._src.interpreters import partial_eval as pe

        jaxpr, _ = pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))
    except (ImportError, AttributeError, TypeError):
        pass
    return _jaxpr_matmul_flops(jaxpr, while_trips, loops)


# ------------------------------------------------------------------ HBM bytes of an optimised HLO module

# bytes per element of each HLO element type (sub-byte types as fractions; a token holds no data)
_ELEMENT_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4,
                  "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16, "s4": 0.5, "u4": 0.5,
                  "s2": 0.25, "u2": 0.25, "s1": 0.125, "u1": 0.125, "token": 0}
_ARRAY_SHAPE = re.compile(r"\b([a-z][a-z0-9]*)\[([^\]]*)\]")
# instructions that move no data of their own: views, tuples, constants and the loop's carry
NO_TRAFFIC = frozenset({"parameter", "tuple", "get-tuple-element", "constant", "bitcast", "after-all",
                        "add-dependency", "opt-barrier", "partition-id", "replica-id", "domain"})
_SLICING = ("gather", "dynamic-slice", "slice")  # read only what they return of operand 0
_IN_PLACE = ("dynamic-update-slice", "scatter")  # write only their update into operand 0


def _element_bytes(dtype: str) -> float:
    if dtype in _ELEMENT_BYTES:
        return _ELEMENT_BYTES[dtype]
    if dtype.startswith("f8"):  # the float8 variants (f8e4m3fn, ...)
        return 1
    if dtype.startswith(("f4", "f6")):
        return 0.5 if dtype.startswith("f4") else 0.75
    raise ValueError(f"HLO byte count: unknown element type {dtype!r}")


def shape_bytes(shape: str) -> float:
    """Bytes of an HLO shape's text: `f32[64,32]{1,0}`, or a tuple `(f32[2]{0}, s8[16]{0})` (summed)."""
    total = 0.0
    for dtype, dims in _ARRAY_SHAPE.findall(shape):
        n = 1
        for d in dims.replace("<=", "").split(","):
            if d.strip():
                n *= int(d)
        total += _element_bytes(dtype) * n
    return total


def _closing(text: str, start: int) -> int:
    """Index of the bracket closing the one at text[start]."""
    pairs = {"(": ")", "{": "}", "[": "]"}
    depth, opening = 0, text[start]
    for i in range(start, len(text)):
        if text[i] == opening:
            depth += 1
        elif text[i] == pairs[opening]:
            depth -= 1
            if depth == 0:
                return i
    raise ValueError(f"HLO text: unbalanced {opening!r} in {text[:80]!r}")


def _split_top(text: str) -> list[str]:
    """Split at the commas outside any brackets."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch in "([{") - (ch in ")]}")
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    return parts + [cur.strip()] if cur.strip() else parts


@dataclass
class HloInstruction:
    name: str
    shape: str  # the result's shape text
    opcode: str
    operands: list  # operand instruction names, in order
    args: str  # the text inside the operand parentheses (a parameter's number)
    attrs: str  # everything after the operand list
    root: bool = False

    def attr(self, key: str) -> str:
        """The computation (or word) of `key=%name`, or ''."""
        m = re.search(r"(?:^|[\s,])" + re.escape(key) + r"=%?([\w.\-]+)", self.attrs)
        return m.group(1) if m else ""

    def called(self, key: str) -> list[str]:
        """The computations of a `key={%a, %b}` list (a conditional's branches)."""
        m = re.search(r"(?:^|[\s,])" + re.escape(key) + r"=\{([^}]*)\}", self.attrs)
        return [p.strip().lstrip("%") for p in m.group(1).split(",") if p.strip()] if m else []


def parse_hlo_instruction(line: str) -> HloInstruction | None:
    """One instruction line of an HLO module's text, or None for anything else."""
    line = line.strip()
    root = line.startswith("ROOT ")
    line = line[5:] if root else line
    m = re.match(r"%?([\w.\-]+) = ", line)
    if not m:
        return None
    name, rest = m.group(1), line[m.end():]
    end = _closing(rest, 0) + 1 if rest.startswith("(") else rest.find(" ")  # a tuple shape, or up to a space
    if end <= 0:
        return None
    shape, rest = rest[:end], rest[end:].lstrip()
    m = re.match(r"([\w\-]+)\(", rest)
    if not m:
        return None
    close = _closing(rest, m.end() - 1)
    args = rest[m.end(): close]
    operands = []
    for part in _split_top(args):
        token = part.split()[-1] if part.split() else ""
        # a name, printed with its % or without (not a literal: constant(false), parameter(0))
        if re.fullmatch(r"%?[A-Za-z_][\w.\-]*", token) and token not in ("true", "false"):
            operands.append(token.lstrip("%"))
    return HloInstruction(name, shape, m.group(1), operands, args, rest[close + 1:], root)


def parse_hlo_module(text: str) -> tuple[dict[str, list[HloInstruction]], str]:
    """An optimised HLO module's text (`Compiled.as_text()`) -> ({computation: instructions}, entry name)."""
    comps: dict[str, list[HloInstruction]] = {}
    entry, current = "", None
    for raw in text.splitlines():
        line = raw.strip()
        if current is None:
            m = re.match(r"(ENTRY )?%?([\w.\-]+) \(.*\{$", line)
            if m and " = " not in line.split("(", 1)[0]:
                current = m.group(2)
                comps[current] = []
                entry = current if m.group(1) else entry
            continue
        if line == "}":
            current = None
            continue
        inst = parse_hlo_instruction(line)
        if inst is not None:
            comps[current].append(inst)
    if not entry:
        raise ValueError("HLO text: no ENTRY computation")
    return comps, entry


def trip_count(inst: HloInstruction) -> int | None:
    """A while loop's trip count, where XLA knows it (its backend_config's known_trip_count)."""
    m = re.search(r'"known_trip_count":\{"n":"(\d+)"', inst.attrs)
    return int(m.group(1)) if m else None


_LIBRARY_GEMM = re.compile(r'custom_call_target="__cublas\$(?:gemm|lt\$matmul)')


def _array_dims(shape: str) -> list[int]:
    """The dimensions of an HLO array shape's text (`bf16[5,4096,320]{2,1,0}` -> [5, 4096, 320])."""
    m = _ARRAY_SHAPE.search(shape)
    if not m:
        return []
    return [int(d) for d in m.group(2).replace("<=", "").split(",") if d.strip()]


def _hlo_dims(attrs: str, key: str) -> list[int]:
    """A dot's dimension list attribute (`lhs_contracting_dims={2}`), [] where absent."""
    m = re.search(re.escape(key) + r"=\{([\d,\s]*)\}", attrs)
    return [int(d) for d in m.group(1).split(",") if d.strip()] if m else []


def _json_dims(attrs: str, key: str) -> list[int]:
    """A library GEMM's dimension list in its backend_config (`"lhs_contracting_dimensions":["1"]`)."""
    m = re.search('"' + re.escape(key) + r'":\[([^\]]*)\]', attrs)
    return [int(d.strip().strip('"')) for d in m.group(1).split(",") if d.strip()] if m else []


@dataclass
class StepBytes:
    per_step: float  # bytes of one gradient step
    how: str  # which loop, and how it was found
    loop: HloInstruction | None = None  # that while loop (None: no loop)


class HloBytes:
    """HBM traffic of an optimised HLO module (`Compiled.as_text()`), counted instruction by instruction.

    Each top-level instruction of a computation (a fusion, a library call such as a cuBLAS GEMM, a copy, ...)
    reads its operands from memory and writes its result: it counts the byte sizes of its operands and of its
    result. Not counted: parameter, tuple, get-tuple-element, constant, bitcast and the other instructions
    that move no data (NO_TRAFFIC); a fusion's internals (on chip). Called computations count as they run: a
    while loop's body and condition times its known trip count (once, and `unknown_trips` counts it, where
    XLA does not know it), the largest branch of a conditional, a call's (a GPU command buffer's) computation
    once. Instructions that touch only part of an operand count that part, as XLA's own cost analysis does:
    a gather, dynamic-slice or slice reads what it returns (not the whole operand: the replay buffers are
    about 1 GiB a seed), a dynamic-update-slice or scatter writes its update in place (the buffer it updates
    is neither read nor written whole); inside a fusion, a fused parameter read only through such slices
    counts the slices, and a root dynamic-update-slice on a parameter counts its update. A custom-call's
    trailing u8/s8 scratch result (cuBLAS's workspace) is not counted.
    """

    def __init__(self, text: str):
        self.comps, self.entry = parse_hlo_module(text)
        self._unknown: set[str] = set()  # while loops of unknown trip count met so far
        self._memo: dict[str, float] = {}

    @property
    def unknown_trips(self) -> int:
        """How many of the while loops counted so far had no known trip count (each counted once a run)."""
        return len(self._unknown)

    # -- one instruction
    def instruction_bytes(self, inst: HloInstruction, shapes: dict[str, str]) -> float:
        """Bytes one execution of a top-level instruction reads and writes (called computations excluded)."""
        op = inst.opcode
        sizes = [shape_bytes(shapes.get(o, "")) for o in inst.operands]
        if op in NO_TRAFFIC or op.endswith(("-done", "-update")) or op in ("while", "conditional", "call"):
            return 0.0
        if op.endswith("-start"):  # an async copy (an async computation is counted as called)
            return 0.0 if inst.attr("calls") else 2.0 * sum(sizes)
        if op in _SLICING:  # read what it returns (and its indices), write it
            return 2.0 * shape_bytes(inst.shape) + sum(sizes[1:])
        if op == "dynamic-update-slice":  # read the update and the indices, write the update
            return 2.0 * sizes[1] + sum(sizes[2:])
        if op == "scatter":  # operands, indices, updates (one operand)
            return sum(sizes[1:]) + sizes[-1]
        if op == "fusion":
            return self._fusion_bytes(inst, sizes)
        result = shape_bytes(inst.shape)
        if op == "custom-call" and inst.shape.startswith("("):
            elems = _split_top(inst.shape[1:-1])
            if len(elems) > 1 and re.match(r"[su]8\[\d+\]", elems[-1]):
                result -= shape_bytes(elems[-1])
        return sum(sizes) + result

    def _fusion_bytes(self, inst: HloInstruction, sizes: list[float]) -> float:
        fused = self.comps.get(inst.attr("calls"))
        if not fused:
            return sum(sizes) + shape_bytes(inst.shape)
        by_name = {i.name: i for i in fused}
        users: dict[str, list[tuple[HloInstruction, int]]] = {}
        for i in fused:
            for pos, o in enumerate(i.operands):
                users.setdefault(o, []).append((i, pos))

        def through_bitcasts(name):  # the value a chain of bitcasts views
            while name in by_name and by_name[name].opcode == "bitcast":
                name = by_name[name].operands[0]
            return by_name.get(name)

        root = next((i for i in fused if i.root), fused[-1])
        outs = [through_bitcasts(o) for o in (root.operands if root.opcode == "tuple" else [root.name])]
        in_place = {o.name for o in outs if o is not None and o.opcode in _IN_PLACE
                    and getattr(through_bitcasts(o.operands[0]), "opcode", "") == "parameter"}

        def read(name: str) -> float:  # bytes read of a fused value: inf where it is read whole
            total = 0.0
            for user, pos in users.get(name, []):
                if user.opcode == "bitcast":
                    total += read(user.name)
                elif user.opcode in _SLICING and pos == 0:
                    total += shape_bytes(user.shape)
                elif user.name in in_place and pos == 0:
                    pass  # updated in place: the update is counted as written
                else:
                    return float("inf")
            return total

        params = {int(i.args): i for i in fused if i.opcode == "parameter"}
        total = 0.0
        for k, size in enumerate(sizes):
            total += min(size, read(params[k].name)) if k in params else size
        shapes = {i.name: i.shape for i in fused}
        for out in outs:
            if out is not None and out.name in in_place:
                update = out.operands[1] if out.opcode == "dynamic-update-slice" else out.operands[-1]
                total += shape_bytes(shapes.get(update, ""))
            elif out is not None:
                total += shape_bytes(out.shape)
        return total

    # -- computations
    def _cost(self, comp: str, kind: str) -> float:
        """One execution of a computation in `kind` ("bytes" or "flops"): its instructions' own figure
        (instruction_bytes or instruction_flops) plus the computations they run (_called)."""
        key = f"{kind}:{comp}"
        if key not in self._memo:
            own = self.instruction_bytes if kind == "bytes" else self.instruction_flops
            shapes = {i.name: i.shape for i in self.comps[comp]}
            self._memo[key] = sum(own(i, shapes) + self._called(i, kind) for i in self.comps[comp])
        return self._memo[key]

    def _called(self, inst: HloInstruction, kind: str) -> float:
        """The computations an instruction runs, in `kind`, as they run: a while loop's body and condition
        times its known trip count (once where unknown, counted in unknown_trips), a conditional's largest
        branch, a call's (a GPU command buffer's) or an async computation's once; a fusion's computation is
        on chip (no bytes) but its matmuls count (flops)."""
        op = inst.opcode
        if op == "fusion":
            calls = inst.attr("calls")
            return self._cost(calls, kind) if kind == "flops" and calls in self.comps else 0.0
        if op == "while":
            trips = trip_count(inst)
            if trips is None:
                self._unknown.add(inst.name)
            return (trips or 1) * (self._cost(inst.attr("body"), kind) + self._cost(inst.attr("condition"), kind))
        if op == "conditional":
            branches = inst.called("branch_computations") or [
                c for c in (inst.attr("true_computation"), inst.attr("false_computation")) if c]
            return max((self._cost(b, kind) for b in branches), default=0.0)
        if op == "call" or (op.endswith("-start") and inst.attr("calls")):
            return self._cost(inst.attr("to_apply") or inst.attr("calls"), kind)
        return 0.0

    def computation_bytes(self, comp: str) -> float:
        """Bytes of one execution of a computation, its called computations included."""
        return self._cost(comp, "bytes")

    def called_bytes(self, inst: HloInstruction) -> float:
        """Bytes of the computations an instruction runs (fusions' are on chip: none)."""
        return self._called(inst, "bytes")

    def breakdown(self, comp: str) -> list[tuple[str, str, float]]:
        """(name, opcode, bytes with its called computations) of each instruction of a computation."""
        shapes = {i.name: i.shape for i in self.comps[comp]}
        return [(i.name, i.opcode, self.instruction_bytes(i, shapes) + self.called_bytes(i))
                for i in self.comps[comp]]

    def outer_loops(self, comp: str | None = None) -> list[HloInstruction]:
        """The while loops a computation runs outside any other loop (through calls and conditionals)."""
        found = []
        for i in self.comps[comp or self.entry]:
            if i.opcode == "while":
                found.append(i)
            elif i.opcode == "conditional":
                branches = i.called("branch_computations") or [i.attr("true_computation"),
                                                                i.attr("false_computation")]
                for b in branches:
                    found += self.outer_loops(b) if b else []
            elif i.opcode == "call" or (i.opcode.endswith("-start") and i.attr("calls")):
                found += self.outer_loops(i.attr("to_apply") or i.attr("calls"))
        return found

    # -- matmul flops (the work XLA runs after its own passes, CSE among them)
    def instruction_flops(self, inst: HloInstruction, shapes: dict[str, str]) -> float:
        """Matmul flops of one execution of an instruction, called computations excluded: a `dot` (at the top
        level or inside a fusion: XLA's GEMM fusions), or a library GEMM (a cuBLAS / cuBLASLt custom-call,
        whose dimension numbers are in its backend_config); 0 for anything else."""
        if inst.opcode == "dot":
            dims = [_hlo_dims(inst.attrs, f"{side}_{kind}_dims")
                    for side in ("lhs", "rhs") for kind in ("batch", "contracting")]
        elif inst.opcode == "custom-call" and _LIBRARY_GEMM.search(inst.attrs):
            dims = [_json_dims(inst.attrs, f"{side}_{kind}_dimensions")
                    for side in ("lhs", "rhs") for kind in ("batch", "contracting")]
        else:
            return 0.0
        if len(inst.operands) < 2:
            return 0.0
        lhs, rhs = (_array_dims(shapes.get(o, "")) for o in inst.operands[:2])
        if inst.opcode == "custom-call" and '"dot_dimension_numbers"' not in inst.attrs and len(rhs) >= 2:
            # no dimension numbers given: a GEMM [..., M, K] x [..., K, N], the leading dimensions batched
            dims = [[], [], list(range(len(rhs) - 2)), [len(rhs) - 2]]
        _, _, rb, rc = dims
        free = [d for i, d in enumerate(rhs) if i not in rb and i not in rc]
        return 2.0 * float(np.prod(lhs)) * float(np.prod(free))

    def computation_flops(self, comp: str) -> float:
        """Matmul flops of one execution of a computation, its called computations (fusions' too) included."""
        return self._cost(comp, "flops")

    def step_flops(self, steps: int) -> float:
        """Matmul flops of one of `steps` loop trips, in the loop step_bytes takes as the step loop."""
        step = self.step_bytes(steps)
        if step.loop is None:
            return self.computation_flops(self.entry) / steps
        w = step.loop
        n = trip_count(w)
        body = self.computation_flops(w.attr("body")) + self.computation_flops(w.attr("condition"))
        return n * body / steps if n and steps % n == 0 else body

    def step_bytes(self, steps: int) -> StepBytes:
        """Bytes of one of `steps` loop trips: the body of the outer while loop that runs the steps.

        That loop is the outer loop whose known trip count divides `steps` (XLA may unroll it, a trip then
        running steps / trips of them) with the most bytes in all; where no such trip count is known, the
        outer loop with the most bytes a trip, a trip taken as one step; with no loop at all (XLA removes a
        loop of one trip), the whole program over `steps`.
        """
        loops = []
        for w in self.outer_loops():
            body = self.computation_bytes(w.attr("body")) + self.computation_bytes(w.attr("condition"))
            loops.append((w, trip_count(w), body))
        known = [(w, n, b) for w, n, b in loops if n and steps % n == 0]
        if known:
            w, n, b = max(known, key=lambda t: t[1] * t[2])
            return StepBytes(n * b / steps, f"body of {w.name} ({n} trips)", w)
        if loops:
            w, n, b = max(loops, key=lambda t: t[2])
            why = f"its trip count {n} does not divide {steps}" if n else "trip count unknown"
            return StepBytes(b, f"body of {w.name} ({why}: taken as one step a trip)", w)
        return StepBytes(self.computation_bytes(self.entry) / steps, f"whole program / {steps} (no loop)")


def loop_body_counted_once(compiled: bool = False, key: str = "flops") -> bool:
    """Whether XLA's cost analysis (of the lowered HLO, or of the compiled program) counts a while
    loop's body once, not once per trip, in its figure `key` ("flops" or "bytes accessed").

    Probed on a scan of 8 matmuls against one matmul (both compile in milliseconds).
    """
    x = jnp.ones((64, 64))
    one = flop_count(lambda a: a @ a, x, compiled=compiled, key=key)
    loop = flop_count(lambda a: jax.lax.scan(lambda c, _: (c @ a, None), a, None, length=8)[0], x,
                      compiled=compiled, key=key)
    return loop < 4 * one


def _best_s(fn, *args, repeats: int, chain: int = 1) -> float:
    """Best wall seconds of `chain` calls of the compiled fn (outputs discarded), over `repeats` samples."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(chain):
            out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / chain)
    return best


def matmul_ceiling(shape: tuple[int, int, int, int], precision: str, dtype: str = "float32",
                   repeats: int = 5) -> float:
    """FLOP/s of a [b, m, k] x [b, k, n] matmul at `precision`, its inputs and result of `dtype` (the run's
    compute_dtype: flax's Dense multiplies bfloat16 inputs into a bfloat16 result) (b = 1: a plain matmul).

    Small shapes run as a scan of dependent products, so launch overhead does not count against them.
    """
    b, m, k, n = shape
    ka, kb = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(ka, (b, m, k), jnp.float32).astype(dtype)
    w = (jax.random.normal(kb, (b, k, n), jnp.float32) / np.sqrt(k)).astype(dtype)
    flop = 2.0 * b * m * k * n
    iters = min(4096, max(1, int(2e11 // flop)))  # each timed call does >= ~0.2 TFLOP (tiny shapes: 4096 products)
    mm = lambda x: jnp.matmul(x, w, precision=precision)  # noqa: E731
    if k == n and iters > 1:
        fn = jax.jit(lambda x: jax.lax.fori_loop(0, iters, lambda _, c: mm(c), x))
    else:
        iters = 1
        fn = jax.jit(mm)
    compiled = fn.lower(a).compile()
    return iters * flop / _best_s(compiled, a, repeats=repeats)


def peak_memory_gib(device) -> str:
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if not stats or "peak_bytes_in_use" not in stats:
        return "n/a"
    return f"{stats['peak_bytes_in_use'] / 2**30:.2f}"


def peak_memory_per_device_gib(devices) -> str:
    """The largest peak_bytes_in_use of `devices` (the ones a sharded run used), or n/a (a CPU keeps none)."""
    peaks = [peak_memory_gib(d) for d in devices]
    known = [float(p) for p in peaks if p != "n/a"]
    return f"{max(known):.2f}" if known else "n/a"


def _hms(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "-"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}"


@dataclass
class TrainerFigures:
    seeds: int
    init_s: float
    compile_s: float  # the fused epoch
    phase_compile_s: tuple[float, float]
    epoch_s: float
    rollout_s: float
    train_s: float
    train_flops: float  # all seeds, one train phase
    collect_env_steps: int  # all seeds, one collection
    peak_gib: str
    epochs: int
    grad_steps: int
    xla_step_bytes: float = float("nan")  # all seeds, one gradient step: XLA's cost analysis (nan: empty)
    xla_body_once: bool = False  # XLA counts a loop's body once: its figure is no step's (see step_bytes)
    hlo_step_bytes: float = float("nan")  # the same, counted on the optimised HLO (HloBytes.step_bytes)
    hlo_how: str = ""  # which loop the HLO count took as the step
    hlo_step_flops: float = float("nan")  # matmul flops of one step of a device's seeds, on the optimised HLO
    flops_how: str = ""  # where the matmul count is a lower bound: the while loops of dynamic trip count
    sequential_steps: int = 0  # the rollout's sequential env steps: 2 passes x H
    devices: int = 1  # the seeds are sharded over this many local devices (Experiment(devices=...))
    state_bytes: int = 0  # the stacked TrainState of all seeds (each device holds 1 / devices of it)

    @property
    def runs_per_hour(self) -> float:
        """Whole runs (seeds) finished per hour at the timed epoch's time: seeds x 3600 / (epochs x epoch s)."""
        return self.seeds * 3600.0 / (self.epochs * self.epoch_s)

    @property
    def steps_per_s(self) -> float:
        return self.grad_steps / self.train_s

    @property
    def step_s(self) -> float:
        """One gradient step's share of the measured train phase (its buffer writes included)."""
        return self.train_s / self.grad_steps

    @property
    def step_bytes(self) -> tuple[float, str]:
        """(bytes of one gradient step, their source): XLA's cost analysis where it has a figure of a step
        (it counts every trip of the loop, so the phase's figure over G is one step's share), else the HLO
        count. Where XLA counts a loop's body once, its figure of the phase is one step's body with its inner
        loops' bodies once each, plus the phase's work outside the loop: no step's, so the HLO count it is."""
        if np.isfinite(self.xla_step_bytes) and not self.xla_body_once:
            return self.xla_step_bytes, "XLA"
        return self.hlo_step_bytes, "HLO count"

    @property
    def rollout_step_ms(self) -> float:
        """Milliseconds of the rollout per sequential control step (all its episodes side by side)."""
        return 1e3 * self.rollout_s / self.sequential_steps if self.sequential_steps else float("nan")

    @property
    def projected_s(self) -> float:
        return self.init_s + self.compile_s + self.epochs * self.epoch_s


def _progress(msg: str) -> None:
    print(f"  {msg}", file=sys.stderr, flush=True)


def phase_programs(tr, placed, hyper, epoch_idx, over_runs=None) -> dict:
    """The trainer's two phases, each vmapped over the seeds as the epoch runs them: name -> (fn, args).

    rollout: the next epoch's collection, beside this epoch's evaluation on an evaluation epoch (`epoch_idx`,
    unbatched as in the epoch); train: the pending collection's buffer writes, then the gradient steps. Both
    return (state, metrics). over_runs: how a one-run function is batched (`Experiment.over_runs`, sharded over
    the devices where there are several); by default jax.vmap.
    """
    over_runs = over_runs or (lambda fn, in_axes: jax.vmap(fn, in_axes=in_axes))
    return dict(
        rollout=(over_runs(tr.rollout, (0, None)), (placed, epoch_idx)),
        train=(over_runs(lambda s, h: tr.train(tr.write(s), h), (0, 0)), (placed, hyper)),
    )


def timed_epoch_kind(cfg) -> str:
    """What the timed epoch 0 is: an evaluation epoch, or one whose rollout collects alone."""
    from globex_jax.trainer import is_eval_epoch

    if bool(is_eval_epoch(0, cfg)):
        return "an evaluation epoch (its rollout runs the evaluation episodes beside the collection)"
    return (f"a non-evaluation epoch (eval_every {cfg.eval_every}: its rollout is the collection alone, no "
            "evaluation episodes)")


def rollout_figures(cfg, sizes) -> tuple[int, int, int, str]:
    """Of the timed rollout of one seed (the next epoch's collection, beside the evaluation's episodes on an
    evaluation epoch: timed_epoch_kind): (env steps the collection gathers, sequential control steps, B: the
    most episodes side by side in one of its passes, the collection's slots in words).

    GLOBEX and PEARL: two passes of one episode (H steps) over `passes.layout`'s B lanes. MetaCURE's family:
    pi_e's meta-episodes of E episodes in a row (D x X of them, beside the T test tasks' exploration), then
    pi's D x (P + Q + R) episodes (beside the T adaptation episodes)."""
    from globex_jax.algos.metacure import passes as mc_passes
    from globex_jax.passes import layout
    from globex_jax.trainer import is_eval_epoch

    T = cfg.num_test_tasks if bool(is_eval_epoch(0, cfg)) else 0
    D, E = cfg.tasks_per_epoch, cfg.exploration_episodes
    if isinstance(sizes, mc_passes.Sizes):
        S = sizes.P + sizes.Q + sizes.R
        words = (f"{D} x ({sizes.X} pi_e meta-episodes of {sizes.E} episodes + {sizes.P} + {sizes.Q} + {sizes.R} "
                 f"pi episodes) of {sizes.H} steps")
        return D * (sizes.X * sizes.E + S) * sizes.H, (sizes.E + 1) * sizes.H, max(D * sizes.X, D * S) + T, words
    words = f"{D} x ({sizes.prior_slots} + {sizes.posterior_slots}) slots of {sizes.H} steps"
    B = layout(D, sizes.prior_slots, sizes.posterior_slots, T, E)[0]
    return D * (sizes.prior_slots + sizes.posterior_slots) * sizes.H, 2 * sizes.H, B, words


def config_from(args):
    """(env, validated config) from the --env, --algo, --preset and --set flags."""
    from envs.registry import make_env
    from experiments.train import parse_overrides
    from globex_jax.config import make_config, validate

    env = make_env(args.env)
    cfg = make_config(env.name, args.algo, args.preset, parse_overrides(args.sets, None),
                      episode_length=env.episode_length)
    if cfg.newton_loop != "while":
        env = make_env(args.env, cfg.newton_loop)
    validate(cfg, env)
    return env, cfg


def bench_trainer(cfg, env, n_seeds: int, repeats: int, once: tuple[bool, bool, bool], fused: bool,
                  phases=("rollout", "train"), devices: int = 1) -> TrainerFigures:
    """Compile and time the fused epoch and its two phases for `n_seeds` vmapped seeds, sharded over
    `devices` local devices as `experiments.train --devices` runs them.

    once: loop_body_counted_once for XLA's flops of the lowered and of the compiled program, and for its
    bytes accessed of the compiled program."""
    from globex_jax.run import Experiment, make_specs

    exp = Experiment(cfg, make_specs(list(range(n_seeds)), {}), env, devices=devices)
    tr = exp.trainer
    t0 = time.perf_counter()
    states = jax.block_until_ready(exp.init_state())  # includes compiling init and the initial collection
    init_s = time.perf_counter() - t0
    on = f" over {devices} devices" if devices > 1 else ""
    _progress(f"{n_seeds} seed(s){on}: init (compile + initial collection) {init_s:.1f} s")
    placed = exp.placed(states)
    _progress(f"timing epoch 0: {timed_epoch_kind(cfg)}")

    def timed(fn, *args):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        return out, time.perf_counter() - t

    compile_s, epoch_s = float("nan"), float("nan")
    # Epoch 0 is timed, fused and in phases: it evaluates with eval_every=1 (the paper's); with eval_every > 1
    # it only collects (timed_epoch_kind).
    ep0 = jax.device_put(np.int32(0), exp.replicated)
    if fused:
        compile_s = exp.compile(states)
        _progress(f"fused epoch compiled in {compile_s:.1f} s")
        (states, _), _ = timed(exp._compiled, states, exp.hyper, ep0)  # first execution: allocations
        epoch_s = float("inf")
        for _ in range(repeats):
            (states, _), dt = timed(exp._compiled, states, exp.hyper, ep0)
            epoch_s = min(epoch_s, dt)
            _progress(f"fused epoch {dt:.3f} s")

    lowered = {}

    def compile_phase(name, fn, *args):
        t = time.perf_counter()
        lowered[name] = jax.jit(fn, donate_argnums=0, compiler_options=compiler_options(exp.env) or None).lower(*args)
        c = lowered[name].compile()
        return c, time.perf_counter() - t

    nan = float("nan")
    programs = phase_programs(tr, placed, exp.hyper, ep0, exp.over_runs)
    compiled, compile_times = {}, {}
    for name in phases:
        compiled[name], compile_times[name] = compile_phase(name, programs[name][0], *programs[name][1])
        _progress(f"{name} compiled in {compile_times[name]:.1f} s")
    # The table's count is the jaxpr's matmuls (matmul_flops), the same on every backend. XLA's counts
    # are printed beside it: of the lowered module (empty on a GPU with jax 0.11) and of the compiled
    # program (on a GPU it misses the library and Triton matmuls).
    flops = xla_bytes = hlo_bytes = hlo_flops = nan
    hlo_how = flops_how = ""
    if "train" in compiled:
        G = cfg.grad_steps_per_epoch
        # counted on the unsharded program: a shard_map's body holds one device's share of the seeds
        flop_fn, flop_args = phase_programs(tr, placed, exp.hyper, ep0)["train"]
        loops: list = []
        flops = matmul_flops(flop_fn, *flop_args, while_trips=1, loops=loops)
        per = G * n_seeds * 1e9
        if loops:  # MetaCURE's per-task oracle rounds: as many as a task's largest multiplicity in the batch
            flops_how = (f"{len(loops)} while loop(s) of dynamic trip count (MetaCURE's per-task oracle rounds) "
                         f"counted one trip a step, {sum(loops) / per:.4f} GFLOP per step and seed a trip: "
                         "GFLOP/step is a lower bound")
            _progress(f"train phase matmuls: {flops_how}")
        xla = [_flops(lowered["train"]) * (G if once[0] else 1), _flops(compiled["train"]) * (G if once[1] else 1)]
        xla = [f"{x / per:.2f}" if x > 0 else "n/a" for x in xla]
        _progress(f"train phase GFLOP per step and seed: {flops / per:.2f} in matmuls (jaxpr); XLA's cost "
                  f"analysis {xla[0]} (lowered), {xla[1]} (compiled for {jax.devices()[0].platform})")
        # HBM bytes of one step: XLA's "bytes accessed" of the compiled phase (its loop body counted once, or
        # every trip: then over G), and the count of the step loop's body in the optimised HLO. Sharded over
        # several devices, the compiled module is one device's (its share of the seeds): bytes per device.
        total = xla_cost(compiled["train"], "bytes accessed")
        if total > 0:
            xla_bytes = total if once[2] else total / G
        hlo = HloBytes(compiled["train"].as_text())
        step = hlo.step_bytes(G)
        unknown = f"; {hlo.unknown_trips} inner loop(s) of unknown trip count counted once"
        hlo_bytes, hlo_how = step.per_step, step.how + (unknown if hlo.unknown_trips else "")
        # the matmuls XLA runs: after its passes (CSE merges the duplicated forward passes of the jaxpr)
        hlo_flops = hlo.step_flops(G)
        _progress(f"train step GFLOP per seed in the optimised HLO's matmuls: "
                  f"{hlo_flops * devices / n_seeds / 1e9:.2f} (jaxpr {flops / per:.2f})")
        _progress(f"train step HBM MB (all seeds): XLA's bytes accessed "
                  f"{f'{xla_bytes / 1e6:.3f}' if total > 0 else 'n/a'} "
                  f"({'the phase, loop body once' if once[2] else 'the phase / G'}), HLO count "
                  f"{hlo_bytes / 1e6:.3f} ({hlo_how})")
        top = sorted(hlo.breakdown(step.loop.attr("body")) if step.loop else [], key=lambda r: -r[2])[:5]
        if top:
            _progress("largest in the step: " + ", ".join(f"{n} ({op}) {b / 1e6:.3f} MB" for n, op, b in top))
    best = {name: float("inf") for name in phases}
    for i in range(repeats + 1):  # the first round warms up (first executions allocate)
        for name in phases:
            args = (states, exp.hyper) if name == "train" else (states, ep0)
            out, dt = timed(compiled[name], *args)
            states = out[0]
            if i:
                best[name] = min(best[name], dt)
            _progress(f"{name} {dt:.3f} s{'' if i else ' (warm-up)'}")
    best = {name: best.get(name, nan) for name in programs}
    if not fused:
        epoch_s = best["rollout"] + best["train"]
    s = tr.sizes
    per_seed, sequential, _, _ = rollout_figures(cfg, s)
    env_steps = n_seeds * per_seed
    figures = TrainerFigures(
        seeds=n_seeds, init_s=init_s, compile_s=compile_s,
        phase_compile_s=tuple(compile_times.get(name, nan) for name in programs),
        epoch_s=epoch_s, rollout_s=best["rollout"], train_s=best["train"],
        train_flops=flops, collect_env_steps=env_steps,
        peak_gib=peak_memory_per_device_gib(jax.local_devices()[:devices]),
        epochs=cfg.epochs, grad_steps=cfg.grad_steps_per_epoch,
        xla_step_bytes=xla_bytes, xla_body_once=once[2], hlo_step_bytes=hlo_bytes, hlo_how=hlo_how,
        hlo_step_flops=hlo_flops, flops_how=flops_how,
        sequential_steps=sequential, devices=devices, state_bytes=exp.state_bytes(),
    )
    del states
    return figures


def parse_counts(text: str) -> list[int]:
    try:
        counts = [int(c) for c in text.split(",") if c]
    except ValueError:
        counts = []
    if not counts or any(c < 1 for c in counts):
        raise ValueError(f"--seeds: comma-separated positive seed counts, e.g. 1,5,20; got {text!r}")
    return counts


def hbm_bandwidth(gbs: float | None, device) -> tuple[float | None, str]:
    """(HBM GB/s the train step is measured against, where that figure comes from): `--hbm-gbs` if given;
    else 4800 on an H200 and 3350 (an H100 SXM's 3.35 TB/s) on any other GPU; none on a CPU."""
    if gbs:
        return gbs, f"{gbs:,.0f} GB/s (--hbm-gbs)"
    if device.platform == "cpu":
        return None, "none on a CPU (--hbm-gbs sets one)"
    if "H200" in device.device_kind:
        return 4800.0, "4,800 GB/s (an H200's 4.8 TB/s; --hbm-gbs sets another)"
    return 3350.0, "3,350 GB/s (an H100's 3.35 TB/s; --hbm-gbs sets another)"


def _num(x: float, spec: str, none: str = "n/a") -> str:
    return format(x, spec) if x is not None and np.isfinite(x) else none


# the speed options that are on/off switches, named on a table's config line when on (fused_critics: fused_words)
SPEED_SWITCHES = ("gemm_reductions", "paired_critics", "paired_encoders")


def fused_words(cfg) -> str:
    """The config line's words for fused_critics: its kernels' launch (GLOBEX_FUSED_* may change it)."""
    if not cfg.fused_critics:
        return ""
    from globex_jax import kernels

    return f", fused_critics true (block rows {kernels.BLOCK_ROWS}, warps {kernels.NUM_WARPS})"


def run_trainer(args) -> int:
    from globex_jax.algos import make_trainer
    from globex_jax.networks import padded

    counts = parse_counts(args.seeds)
    phases = tuple(p for p in args.phases.split(",") if p)
    if not phases or any(p not in ("rollout", "train") for p in phases):
        raise ValueError(f"--phases: a comma-separated subset of rollout,train; got {args.phases!r}")
    env, cfg = config_from(args)
    from globex_jax.run import check_divides, resolve_devices

    devices = resolve_devices(args.devices)
    for count in counts:  # before anything compiles
        check_divides(count, devices)
    if args.repeats < 1:
        raise ValueError(f"--repeats: a positive integer, got {args.repeats}")
    if args.hbm_gbs is not None and not args.hbm_gbs > 0:
        raise ValueError(f"--hbm-gbs: a positive bandwidth in GB/s, got {args.hbm_gbs}")
    prec, dtype = cfg.matmul_precision, cfg.compute_dtype
    widest = padded(max(cfg.rl_hidden), cfg.pad_hidden_to)  # the matmuls' own width, padded or not
    rows_step = cfg.meta_batch * cfg.batch_size
    once = (loop_body_counted_once(compiled=False), loop_body_counted_once(compiled=True),
            loop_body_counted_once(compiled=True, key="bytes accessed"))
    device = jax.devices()[0]
    bandwidth, bandwidth_note = hbm_bandwidth(args.hbm_gbs, device)
    # an 8192^3 product takes many seconds on a CPU
    n = args.ceiling_size or (1024 if device.platform == "cpu" else 8192)
    big = matmul_ceiling((1, n, n, n), prec, dtype)
    print(f"ceiling {n}^3 {dtype} matmul at {prec}: {big / 1e12:.1f} TFLOP/s", flush=True)
    s = make_trainer(cfg, env).sizes  # the algorithm's own episode sizes
    _, sequential, B, slots_words = rollout_figures(cfg, s)
    floor_env = env.name in MJX_ENVS and "rollout" in phases and not args.no_floor
    floor_steps = min(s.H, 100)

    header = (
        "| seeds | devices | compile epoch s | compile rollout / train s | init s | epoch s | rollout s | train s "
        "| train steps/s | GFLOP/step: jaxpr / HLO | train TFLOP/s | % of N^3 | % of step shape "
        "| HBM MB/step: XLA / HLO count | HBM GB/s (from) | % of HBM "
        "| rollout ms/seq step | floor ms/step (batch) | rollout / floor "
        "| collected env steps/s of rollout | env steps/s per device | state GiB per device "
        "| peak GiB per device | runs/h (per device) | projected run |"
    )
    rows = [header, "|" + "---|" * (header.count("|") - 1)]
    shapes, loops, flop_notes = [], [], []
    print(header, flush=True)
    for count in counts:
        shape = (count, rows_step, widest, widest)
        step_ceiling = matmul_ceiling(shape, prec, dtype)
        shapes.append(f"{count} x [{rows_step}, {widest}] x [{widest}, {widest}]: {step_ceiling / 1e12:.1f} TFLOP/s")
        f = bench_trainer(cfg, env, count, args.repeats, once, not args.no_fused, phases, devices)
        achieved = f.train_flops / f.train_s
        step_bytes, source = f.step_bytes
        gbs = step_bytes / f.step_s / 1e9
        if f.hlo_how:
            loops.append(f"{count} seed(s): {f.hlo_how}")
        if f.flops_how:
            flop_notes.append(f"{count} seed(s): {f.flops_how}")
        floor_ms = float("nan")
        if floor_env:
            _progress(f"floor: raw mjx.step at batch {count} x {B}, {floor_steps} steps a scan")
            floor = bench_floor(env, count * B, floor_steps, jax.random.PRNGKey(0))
            for _ in range(args.repeats):
                floor.sample()
            floor_ms = floor.best_ms
            del floor
        floor_cell = f"{_num(floor_ms, '.3f')} ({count * B})" if floor_env else "n/a"
        row = (
            f"| {f.seeds} | {f.devices} | {f.compile_s:.1f} | {' / '.join(f'{c:.1f}' for c in f.phase_compile_s)} "
            f"| {f.init_s:.1f} | {f.epoch_s:.3f} | {f.rollout_s:.3f} | {f.train_s:.3f} "
            f"| {f.steps_per_s:,.0f} | {f.train_flops / f.grad_steps / f.seeds / 1e9:.2f} / "
            f"{_num(f.hlo_step_flops * f.devices / f.seeds / 1e9, '.2f')} "
            f"| {achieved / 1e12:.2f} | {100 * achieved / big:.1f} | {100 * achieved / step_ceiling:.1f} "
            f"| {_num(f.xla_step_bytes / 1e6, '.2f')} / {_num(f.hlo_step_bytes / 1e6, '.2f')} "
            f"| {f'{gbs:,.1f} ({source})' if np.isfinite(gbs) else 'n/a'} "
            f"| {_num(100 * gbs / bandwidth if bandwidth else None, '.1f')} "
            f"| {_num(f.rollout_step_ms, '.3f')} "
            f"| {floor_cell} "
            f"| {_num(f.rollout_step_ms / floor_ms, '.2f')} "
            f"| {f.collect_env_steps / f.rollout_s:,.0f} | {f.collect_env_steps / f.rollout_s / f.devices:,.0f} "
            f"| {f.state_bytes / f.devices / 2**30:.3g} | {f.peak_gib} "
            f"| {_num(f.runs_per_hour, ',.2f')} ({_num(f.runs_per_hour / f.devices, ',.2f')}) "
            f"| {_hms(f.projected_s)} |"
        )
        rows.append(row)
        print(row, flush=True)

    no_floor = ("the env is pure JAX (no MJX step)" if env.name not in MJX_ENVS else
                "--no-floor" if args.no_floor else "no rollout phase timed")
    lines = [
        *provenance(args),
        f"- config: {cfg.env} {cfg.algo}, preset {args.preset}, matmul_precision {prec}, compute_dtype "
        f"{dtype}{f', pad_hidden_to {cfg.pad_hidden_to}' if cfg.pad_hidden_to else ''}"
        f"{''.join(f', {name} true' for name in SPEED_SWITCHES if getattr(cfg, name))}"
        f"{fused_words(cfg)}; {cfg.epochs} epochs of "
        f"{slots_words}, "
        f"{cfg.grad_steps_per_epoch} gradient steps (meta_batch {cfg.meta_batch}, batch {cfg.batch_size}, "
        f"rl_hidden {'-'.join(map(str, cfg.rl_hidden))}), evaluation of {cfg.num_test_tasks} test tasks "
        f"every {cfg.eval_every} epoch(s)",
        f"- epoch s and rollout s time epoch 0: {timed_epoch_kind(cfg)}",
        f"- ceilings at {prec}, {dtype} inputs and result: {n}^3 matmul {big / 1e12:.1f} TFLOP/s; step shape "
        + "; ".join(shapes),
        "- epoch s: best of {r} fused epochs (write + train + rollout, one program); rollout s (the next "
        "epoch's collection, beside this epoch's evaluation on an evaluation epoch) and "
        "train s (write + gradient steps): best of {r} runs of each phase, compiled apart; train steps/s: "
        "gradient steps of one seed per second (each step updates every vmapped seed); GFLOP/step: per seed, "
        "the matmuls of the train phase's jaxpr after "
        "dead-code elimination (2 x M x K x N each; the same on every backend; XLA's own counts are printed "
        "beside the run), and of the step loop's body in the optimised HLO (every dot, inside fusions too, "
        "and every cuBLAS GEMM: the matmuls XLA runs after its passes, whose CSE merges the jaxpr's "
        "duplicated forward passes; `HloBytes.step_flops`); train TFLOP/s: the jaxpr's count over train s; "
        "projected run: init + compile + epochs x "
        "epoch s; runs/h: seeds x 3600 / (epochs x epoch s), whole runs an hour at the timed epoch's pace, and "
        "in brackets that over the devices; state GiB per device: the stacked TrainState's bytes over the "
        "devices (each holds seeds / devices runs); peak GiB per device: the largest device peak_bytes_in_use "
        "of the process so far (n/a on CPU)".format(r=args.repeats),
        f"- devices: {devices} local {jax.local_devices()[0].platform} device(s) of "
        f"{len(jax.local_devices())}; the seeds are sharded along the run axis (`experiments.train --devices`: "
        "shard_map of the vmapped programs over a 1-D mesh, no communication)"
        + ("; with several, train s, rollout s and epoch s are the wall time of all devices together, and HBM "
           "MB/step, HBM GB/s and % of HBM are one device's (its compiled module holds its share of the seeds)"
           if devices > 1 else ""),
        "- HBM MB/step: one gradient step of all seeds. XLA: the compiled train phase's cost-analysis "
        + ("`bytes accessed` as it is (XLA counts a loop's body once here, inner loops' too, so the figure "
           "is no step's: one step's body, its inner loops once, plus the phase's work outside the step "
           "loop; shown, not used)" if once[2] else
           "`bytes accessed` over grad_steps_per_epoch (XLA counts every trip of a loop here; the phase's "
           "buffer writes are spread over the steps)")
        + "; n/a where the analysis is empty. HLO count: in the optimised HLO (`Compiled.as_text()`), the "
        "body of the while loop that runs the steps, every top-level instruction's operands and result "
        "(fusions, library calls, copies; parameter, tuple, get-tuple-element, constant and bitcast "
        "excluded; gathers, dynamic slices and in-place updates count the part they touch, as XLA's "
        "analysis does; inner loops times their trip counts: `HloBytes`). HBM GB/s: XLA's figure where it "
        "has one of a step, else the HLO count (the cell names which), over train s / grad_steps_per_epoch; "
        "% of HBM: of " + bandwidth_note,
        "- rollout ms/seq step: rollout s over its {} sequential control steps ({}); floor ms/step: the "
        "raw mjx.step floor (`speed envs`' floor: n_frames mjx.step calls on the task's model, random "
        "controls, scans of {} steps, best of {} samples) at the rollout's batch, seeds x B = seeds x {} "
        "episodes side by side in a pass (passes.layout); {}".format(
            sequential, "2 passes of H" if sequential == 2 * s.H else "pi_e's E x H, then pi's H",
            floor_steps, args.repeats, B,
            "rollout / floor: their ratio" if floor_env else f"n/a here: {no_floor}"),
    ] + ([f"- the HLO count's step loop: {'; '.join(loops)}"] if loops else []) + (
        [f"- the matmul count: {'; '.join(flop_notes)}"] if flop_notes else [])
    _report(f"trainer: {datetime.date.today().isoformat()}, {machine()}", lines, rows, args.out)
    return 0


# ------------------------------------------------------------------ profile

MATMUL_MARKS = ("gemm", "cublas", "cutlass", "xmma", "matmul", "dot")


def op_kind(name: str) -> str:
    """A coarse kind for a device kernel or HLO op name: matmul, copy or fusion/other."""
    low = name.lower()
    if any(m in low for m in MATMUL_MARKS):
        return "matmul"
    if "memcpy" in low or "memset" in low or low.startswith(("copy", "dynamic-update-slice")):
        return "copy"
    return "fusion/other"


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name -> source op_name from an optimised HLO module's text (where it has one)."""
    names = {}
    for line in hlo_text.splitlines():
        line = line.strip()
        if line.startswith("ROOT "):
            line = line[5:]
        if not line.startswith("%") or " = " not in line or 'op_name="' not in line:
            continue
        inst = line[1:line.index(" = ")]
        names[inst] = line.split('op_name="', 1)[1].split('"', 1)[0]
    return names


def kernel_source(hlo_op: str, kernel: str, sources: dict[str, str]) -> str:
    """The source op_name of a kernel: its HLO op's, or, where the op is a wrapper without one (a
    GPU command buffer runs many kernels), the HLO instruction the kernel is named after
    (`gemm_fusion_dot_187` is `gemm_fusion_dot.187`). Library kernels (cuBLAS) stay unnamed."""
    if hlo_op in sources:
        return sources[hlo_op]
    head, _, tail = kernel.rpartition("_")
    return sources.get(f"{head}.{tail}", "") if tail.isdigit() else sources.get(kernel, "")


def source_module(op_name: str) -> str:
    """The network an op belongs to, from its op_name: the first flax module scope (CamelCase, as
    `jvp(Scalar)` or `transpose(jvp(GaussianEncoder))`), with 'backward' for transposes."""
    if not op_name:
        return "(unnamed: library kernel)"
    for part in op_name.split("/"):
        name = part
        for wrap in ("transpose(", "jvp(", "vmap(", ")"):
            name = name.replace(wrap, "")
        if name[:1].isupper():
            return name + (" backward" if "transpose(" in op_name else "")
    return "(outside the networks)"


def kernel_table(trace: dict, runs: int) -> tuple[list[dict], dict]:
    """Aggregate the kernels of a profiler trace (`*.trace.json.gz`, Chrome trace format).

    Kernels are the complete ('X') events carrying an `hlo_op` argument on a device process
    (process name with '/device:'), or, where the trace has none (a CPU run), on the host.
    Returns one row per (hlo_op, kernel name), longest total first, each with its count and
    total microseconds divided by `runs`, and a summary: busy microseconds per run (the union of
    the kernels' intervals, so overlapping streams are not counted twice) and the span from the
    first kernel's start to the last one's end, per run.
    """
    procs = {e["pid"]: e.get("args", {}).get("name", "") for e in trace.get("traceEvents", [])
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    events = [e for e in trace.get("traceEvents", [])
              if e.get("ph") == "X" and "hlo_op" in (e.get("args") or {}) and "dur" in e]
    device = [e for e in events if "/device:" in procs.get(e["pid"], "")]
    events = device or events
    rows: dict[tuple[str, str], dict] = {}
    for e in events:
        key = (e["args"]["hlo_op"], e["name"])
        r = rows.setdefault(key, dict(hlo_op=key[0], kernel=key[1], count=0, us=0.0))
        r["count"] += 1
        r["us"] += float(e["dur"])
    out = sorted(rows.values(), key=lambda r: -r["us"])
    for r in out:
        r["count"] /= runs
        r["us"] /= runs
    spans = sorted((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in events)
    busy, end = 0.0, -np.inf
    for s, t in spans:
        if t > end:
            busy += t - max(s, end)
            end = t
    summary = dict(
        kernels=len(events) / runs,
        busy_us=busy / runs,
        span_us=(spans[-1][1] - spans[0][0]) / runs if spans else 0.0,
        device=bool(device),
    )
    return out, summary


def _latest_trace(trace_dir: str) -> dict:
    import glob
    import gzip
    import json

    files = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.trace.json.gz")),
                   key=os.path.getmtime)
    if not files:
        raise ValueError(f"no *.trace.json.gz under {trace_dir}/plugins/profile")
    with gzip.open(files[-1], "rb") as f:
        return json.load(f)


def run_profile(args) -> int:
    """Compile one phase, time it, run it under the JAX profiler and print where the device time goes."""
    from globex_jax.run import Experiment, _placed, make_specs

    if args.phase not in ("rollout", "train"):
        raise ValueError(f"--phase: one of rollout, train; got {args.phase!r}")
    if args.runs < 1 or args.top < 1:
        raise ValueError("--runs and --top: positive integers")
    counts = parse_counts(args.seeds)
    if len(counts) != 1:
        raise ValueError(f"--seeds: one seed count for a profile, e.g. 5; got {args.seeds!r}")
    seeds = counts[0]
    env, cfg = config_from(args)
    exp = Experiment(cfg, make_specs(list(range(seeds)), {}), env)
    tr = exp.trainer
    t0 = time.perf_counter()
    states = jax.block_until_ready(exp.init_state())
    init_s = time.perf_counter() - t0
    placed = _placed(states)
    ep0 = jnp.int32(0)  # what speed trainer times: see timed_epoch_kind
    fn, fargs = phase_programs(tr, placed, exp.hyper, ep0)[args.phase]
    t0 = time.perf_counter()
    lowered = jax.jit(fn, compiler_options=compiler_options(exp.env) or None).lower(*fargs)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    call_args = (states, exp.hyper) if args.phase == "train" else (states, ep0)
    wall_s = _best_s(compiled, *call_args, repeats=args.repeats)
    os.makedirs(args.trace_dir, exist_ok=True)
    hlo_text = compiled.as_text()
    with open(os.path.join(args.trace_dir, f"{args.phase}.hlo.txt"), "w") as f:
        f.write(hlo_text)
    with jax.profiler.trace(args.trace_dir):
        for _ in range(args.runs):
            out = compiled(*call_args)
        jax.block_until_ready(out)
    rows, summary = kernel_table(_latest_trace(args.trace_dir), args.runs)
    sources = hlo_op_names(hlo_text)
    steps = cfg.grad_steps_per_epoch if args.phase == "train" else 1
    per = "step" if args.phase == "train" else "run"
    busy = summary["busy_us"] / steps

    def summed_by(title, key):  # one table row per key of the kernels, longest first
        sums: dict[str, list[float]] = {}
        for r in rows:
            acc = sums.setdefault(key(r), [0.0, 0.0])
            acc[0] += r["count"] / steps
            acc[1] += r["us"] / steps
        return [f"| {title} | kernels / {per} | us / {per} | % of busy |", "|---|---|---|---|"] + [
            f"| {k} | {c:.1f} | {u:.1f} | {100 * u / max(busy, 1e-9):.1f} |"
            for k, (c, u) in sorted(sums.items(), key=lambda kv: -kv[1][1])]

    table = summed_by("kind", lambda r: op_kind(r["kernel"] + " " + r["hlo_op"])) + [""] + summed_by(
        "network (from the op's source)", lambda r: source_module(kernel_source(r["hlo_op"], r["kernel"], sources)))
    top = [f"| hlo op | kernel | kind | calls / {per} | us / {per} | % of busy | source op |", "|---|---|---|---|---|---|---|"]
    for r in rows[: args.top]:
        src = kernel_source(r["hlo_op"], r["kernel"], sources)
        top.append(
            f"| {r['hlo_op']} | {r['kernel'][:60]} | {op_kind(r['kernel'] + ' ' + r['hlo_op'])} "
            f"| {r['count'] / steps:.2f} | {r['us'] / steps:.1f} | {100 * r['us'] / steps / max(busy, 1e-9):.1f} "
            f"| {src[-90:]} |"
        )
    lines = [
        *provenance(args),
        f"- {cfg.env} {cfg.algo}, preset {args.preset}, {seeds} seed(s), matmul_precision {cfg.matmul_precision}, "
        f"phase {args.phase}" + (f" ({steps} gradient steps)" if args.phase == "train"
                                 else f" of epoch 0, {timed_epoch_kind(cfg)}"),
        f"- init {init_s:.1f} s; phase compile {compile_s:.1f} s (persistent cache off); unprofiled wall "
        f"{wall_s:.4f} s a run (best of {args.repeats}), {1e6 * wall_s / steps:.1f} us a {per}",
        f"- profiled ({args.runs} run(s)): {summary['kernels'] / steps:.1f} kernels a {per}, "
        f"{'device' if summary['device'] else 'host'} busy {busy:.1f} us a {per} "
        f"({100 * busy * steps / max(1e6 * wall_s, 1e-9):.0f}% of the unprofiled wall), "
        f"span {summary['span_us'] / steps:.1f} us a {per}",
        f"- trace and optimised HLO in `{args.trace_dir}`",
    ]
    print("\n".join(lines + [""] + table + [""] + top), flush=True)
    _report(f"profile: {datetime.date.today().isoformat()}, {machine()}", lines, table + [""] + top, args.out,
            echo=False)
    return 0


def parse_launches(text: str) -> list[tuple[int, int]]:
    """'64x8,128x16' -> [(64, 8), (128, 16)]: the fused kernels' block rows x warps."""
    out = []
    for item in text.split(","):
        try:
            rows, warps = (int(v) for v in item.strip().lower().split("x"))
        except ValueError:
            raise ValueError(f"--launch: ROWSxWARPS items, e.g. 64x8,128x16; got {item!r}") from None
        out.append((rows, warps))
    return out


def _kernel_rows(args, hidden, dtype, launches) -> list[str]:
    """`speed kernels`' table rows: each program's compile, timings, counts and errors."""
    from globex_jax import kernels
    from globex_jax.networks import Scalar

    keys = jax.random.split(jax.random.PRNGKey(0), args.seeds + 1)
    x = jax.random.normal(keys[0], (args.seeds, args.rows, args.input), jnp.float32)
    flax_mlp = {g: Scalar(hidden, dtype=dtype, gemm=g) for g in (False, True)}
    params = jax.vmap(lambda k: flax_mlp[False].init(k, x[0, :1]))(keys[1:])

    def with_flax(gemm):
        return lambda p, x: flax_mlp[gemm].apply(p, x)

    def with_kernels(rows, warps):
        def f(p, x):
            ls = [p["params"]["MLP_0"][f"Dense_{i}"] for i in range(len(hidden) + 1)]
            return kernels.fused_mlp(x.astype(dtype), [d["kernel"] for d in ls], [d["bias"] for d in ls],
                                     block_rows=rows, num_warps=warps)
        return f

    def reference(p, x):  # float32 at highest, layer by layer
        y = x
        for i in range(len(hidden)):
            d = p["params"]["MLP_0"][f"Dense_{i}"]
            y = jnp.maximum(jnp.matmul(y, d["kernel"], precision="highest") + d["bias"], 0.0)
        d = p["params"]["MLP_0"][f"Dense_{len(hidden)}"]
        return (jnp.matmul(y, d["kernel"], precision="highest") + d["bias"])[..., 0]

    def loss(f):
        return lambda p, x: jnp.sum(jnp.sin(f(p, x)))

    def programs(f):
        """(forward, forward + backward) over the seeds, and a loop of `calls` dependent calls of each."""
        fwd = jax.vmap(f)
        both = jax.vmap(jax.value_and_grad(loss(f), argnums=(0, 1)))

        def fwd_loop(p, x):
            def body(_, x):
                return x + 1e-30 * jnp.mean(fwd(p, x))
            return jax.lax.fori_loop(0, args.calls, body, x)

        def both_loop(p, x):
            def body(_, c):
                x, acc = c
                v, (g, dx) = both(p, x)
                return x + 1e-30 * dx, acc + jnp.sum(v) + sum(jnp.sum(leaf) for leaf in jax.tree.leaves(g))
            return jax.lax.fori_loop(0, args.calls, body, (x, jnp.float32(0)))

        return fwd, both, fwd_loop, both_loop

    ref_y = jax.jit(jax.vmap(reference))(params, x)
    ref_g = jax.jit(jax.vmap(jax.grad(loss(reference), argnums=(0, 1))))(params, x)
    variants = [("flax layers", "-", with_flax(False)), ("flax layers, gemm_reductions", "-", with_flax(True))]
    variants += [("fused kernels", f"{r} x {w}", with_kernels(r, w)) for r, w in launches]
    rows = []
    for name, launch, f in variants:
        _progress(f"kernels: {name} {launch}")
        fwd, both, fwd_loop, both_loop = programs(f)
        try:
            t0 = time.perf_counter()
            both_c = jax.jit(both).lower(params, x).compile()
            compile_s = time.perf_counter() - t0
            y = jax.jit(fwd)(params, x)
            _, g = both_c(params, x)
            loops = [jax.jit(fn).lower(params, x).compile() for fn in (fwd_loop, both_loop)]
            fwd_s, both_s = (_best_s(c, params, x, repeats=args.repeats) / args.calls for c in loops)
        except Exception as e:  # a launch the GPU cannot compile or run: say so, and go on
            rows.append(f"| {name} | {launch} | failed: {type(e).__name__}: {str(e).splitlines()[0][:120]} "
                        "| | | | | | | |")
            continue
        err_y = float(jnp.max(jnp.abs(y - ref_y)) / jnp.max(jnp.abs(ref_y)))
        err_g = max(float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-30))
                    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(ref_g)))
        flop = matmul_flops(both, params, x)
        hbm = HloBytes(both_c.as_text())
        moved = hbm.computation_bytes(hbm.entry)
        rows.append(f"| {name} | {launch} | {compile_s:.1f} | {1e6 * fwd_s:.1f} | {1e6 * both_s:.1f} "
                    f"| {flop / both_s / 1e12:.1f} | {moved / 1e6:.1f} | {moved / both_s / 1e9:.0f} "
                    f"| {err_y:.1e} | {err_g:.1e} |")
    return rows


def run_kernels(args) -> int:
    """The critic's MLP alone, vmapped over seeds as the train step runs it: flax's layers (as with
    fused_critics off, with and without gemm_reductions) against the fused kernels at each launch."""
    from globex_jax import kernels

    hidden = tuple(int(w) for w in args.hidden.split(","))
    kernels.check_widths(hidden)
    dtype = jnp.dtype(args.dtype)
    if args.seeds < 1 or args.rows < 1 or args.input < 1 or args.calls < 1 or args.repeats < 1:
        raise ValueError("--seeds, --rows, --input, --calls and --repeats: positive integers")
    launches = parse_launches(args.launch)
    with jax.default_matmul_precision(args.matmul_precision):
        rows = _kernel_rows(args, hidden, dtype, launches)
    header = ["| program | launch (rows x warps) | compile s (fwd + bwd) | forward us | forward + backward us "
              "| TFLOP/s (fwd + bwd, counted) | HBM MB (fwd + bwd, HLO count) | GB/s | max rel err y | "
              "max rel err grads |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines = [
        *provenance(args),
        f"- the critic's MLP: {args.seeds} seed(s) vmapped, {args.rows} rows, input {args.input}, hidden "
        f"{'-'.join(map(str, hidden))}, 1-wide output; compute_dtype {args.dtype}, matmul_precision "
        f"{args.matmul_precision}; forward + backward: the value and the gradients of sum(sin(y)) with respect to "
        "the parameters and the input",
        f"- us: a call's wall time, best of {args.repeats} loops of {args.calls} dependent calls compiled as one "
        "program; TFLOP/s: matmul_flops of one call (a kernel's tile products times its grid; the kernels "
        "multiply the input padded to a power of two) over that time; HBM MB: HloBytes over one compiled call "
        "(a kernel counts its operands and results); errors: the largest absolute difference from the float32 "
        "layers at highest over the largest absolute reference value, for y and for each gradient (the worst)",
    ]
    title = f"kernels: {datetime.date.today().isoformat()}, {machine()}"
    print("\n".join(["", f"## {title}", "", *lines, "", *header, *rows]), flush=True)
    _report(title, lines, header + rows, args.out, echo=False)
    return 0


def run_checkpoint(args) -> int:
    """What a checkpoint costs a run, on a real TrainState: how long save() holds up the run (the staging) for
    each --staging, the next epoch's time after it against an epoch without a save, and the background write
    (the copy to host memory that is left, the digest and orbax's write)."""
    import shutil

    from globex_jax.checkpoint import STAGINGS, Checkpoints
    from globex_jax.run import Experiment, make_specs

    stagings = [x for x in args.staging.split(",") if x]
    if not stagings or any(x not in STAGINGS for x in stagings):
        raise ValueError(f"--staging: a comma-separated list of {', '.join(STAGINGS)}; got {args.staging!r}")
    seeds = parse_counts(args.seeds)
    if len(seeds) != 1:
        raise ValueError(f"--seeds: one seed count, got {args.seeds!r}")
    if args.saves < 1 or args.repeats < 1:
        raise ValueError("--saves and --repeats: positive integers")
    if os.path.exists(args.dir):
        raise ValueError(f"--dir: {args.dir} exists; name a new directory (it is removed afterwards)")
    env, cfg = config_from(args)
    exp = Experiment(cfg, make_specs(list(range(seeds[0])), {}), env)
    state_gib = exp.check_memory() / 2**30
    t0 = time.perf_counter()
    states = jax.block_until_ready(exp.init_state())
    init_s = time.perf_counter() - t0
    epoch_idx = 0
    plain = compile_s = None
    if args.epoch:
        compile_s = exp.compile(states)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            states, _ = exp.epoch(states, epoch_idx)
            times.append(time.perf_counter() - t0)
            epoch_idx += 1
        plain = min(times)
    header = ["| staging (used) | save | save returns s | next epoch s | epoch without a save s | extra s | "
              "background write s | left after the epoch s |", "|---|---|---|---|---|---|---|---|"]
    print("\n".join(header), flush=True)
    rows = []
    try:
        for staging in stagings:
            ckpt = Checkpoints(os.path.join(args.dir, staging), 1, staging)
            try:
                for i in range(args.saves):
                    t0 = time.perf_counter()
                    ckpt.save(epoch_idx, states, dict(config={}, runs=[], wall_s=0.0))
                    t_save = time.perf_counter() - t0
                    t_epoch = None
                    if args.epoch:
                        states, _ = exp.epoch(states, epoch_idx)
                        t_epoch = time.perf_counter() - t0 - t_save
                    epoch_idx += 1
                    t1 = time.perf_counter()
                    ckpt.wait()
                    t_wait = time.perf_counter() - t1
                    extra = None if t_epoch is None else t_save + t_epoch - plain
                    rows.append(f"| {staging} ({ckpt.last_staging}) | {i + 1} | {t_save:.3f} | {_num(t_epoch, '.3f')}"
                                f" | {_num(plain, '.3f')} | {_num(extra, '.3f')} | {ckpt.last_write_s:.3f} | "
                                f"{t_wait:.3f} |")
                    print(rows[-1], flush=True)
            finally:
                ckpt.close()
    finally:
        shutil.rmtree(args.dir, ignore_errors=True)
    lines = [
        *provenance(args),
        f"- {env.name}, {cfg.algo}, preset {args.preset}{' ' + ' '.join(args.sets) if args.sets else ''}; "
        f"{seeds[0]} seed(s) vmapped; TrainState {state_gib:.2f} GiB (all seeds); init {init_s:.1f} s"
        + (f"; the epoch compiled in {compile_s:.1f} s" if compile_s is not None else ""),
        "- save returns: the time save() holds up the run (staging: `host` copies the state to host memory, "
        "`device` queues a copy on the device); next epoch: the epoch that follows, from save()'s return to its "
        f"metrics; epoch without a save: the best of {args.repeats} epochs before the saves; extra: save + next "
        "epoch - epoch without a save, what the checkpoint costs the run; background write: the save's time on "
        "its thread (the copy to host memory left, the digest, orbax's write); left after the epoch: what the "
        f"run waits for at its next save or at the end; checkpoints written under {args.dir} (removed after)",
    ]
    title = f"checkpoint: {datetime.date.today().isoformat()}, {machine()}"
    _report(title, lines, header + rows, args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.speed", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("envs", help="MJX env throughput: ours, the raw mjx.step floor and brax's MJX envs")
    p.add_argument("--envs", default=",".join(n for n, robot in MJX_ENVS.items() if robot not in NO_BRAX),
                   help="comma-separated env names (default: the robots brax has too; MetaWorld's by name)")
    p.add_argument("--batch-sizes", default="1,64,1024", help="comma-separated batch sizes")
    p.add_argument("--steps", type=int, help="control steps per timed scan (default 100, quick 20)")
    p.add_argument("--repeats", type=int, help="timed samples, best kept (default 5, quick 3)")
    p.add_argument("--quick", action="store_true", help="fewer steps and repeats, for CPUs")
    p.add_argument(
        "--solver",
        default="default",
        help="our solver options: default (each env's own), xml (the reference: brax's MJCF options) or "
        "ITER,LS_ITER,EULERDAMP (one set for every env)",
    )
    p.add_argument("--newton-loop", dest="newton_loop", choices=("while", "fixed"), default="while",
                   help="how our envs (and the floor) run MJX's Newton loop: MJX's while loop, or a loop of "
                   "`iterations` trips with the same results and no host round trip a trip on a GPU "
                   "(envs/mjx_base.py, SolverOptions.newton_loop)")
    p.add_argument("--no-floor", action="store_true", help="skip the raw mjx.step floor")
    p.add_argument("--no-brax", action="store_true", help="skip brax's MJX environments")
    p.add_argument("--out", default="", metavar="FILE",
                   help="markdown file to append the table to (default: print only)")
    p.set_defaults(func=run_envs)

    def run_flags(p, seeds_help):
        p.add_argument("--env", default="cheetah-vel", help="environment name")
        p.add_argument("--algo", default="globex", help="globex or pearl")
        p.add_argument("--preset", default="paper", help="paper, cpu or tiny")
        p.add_argument("--seeds", default="1", help=seeds_help)
        p.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                       help="override a config field, e.g. matmul_precision=high; repeatable")

    p = sub.add_parser("trainer", help="compile time, epoch split, FLOP/s and memory of the compiled trainer")
    run_flags(p, "comma-separated seed counts, each one vmapped program, e.g. 1,5,20")
    p.add_argument("--devices", default=None, metavar="N|all",
                   help="shard each seed count over N local devices (or all), as experiments.train --devices "
                        "does; each count must divide by N. Default 1")
    p.add_argument("--repeats", type=int, default=2, help="timed epochs and phase runs, best kept")
    p.add_argument("--ceiling-size", type=int, default=None,
                   help="N of the N^3 matmul ceiling (default 8192; 1024 on a CPU)")
    p.add_argument("--phases", default="rollout,train",
                   help="phases to compile and time apart (a subset of rollout,train)")
    p.add_argument("--no-fused", action="store_true",
                   help="skip the fused epoch (its compile); the epoch time is then the phases' sum")
    p.add_argument("--hbm-gbs", type=float, default=None, metavar="GB/S",
                   help="HBM bandwidth the train step's bytes are measured against (default: 3350, an H100's "
                        "3.35 TB/s; 4800 on an H200; none on a CPU)")
    p.add_argument("--no-floor", action="store_true",
                   help="skip the raw mjx.step floor at the rollout's batch (MJX envs)")
    p.add_argument("--out", default="", metavar="FILE",
                   help="markdown file to append the table to (default: print only)")
    p.set_defaults(func=run_trainer)

    p = sub.add_parser("profile", help="where one phase's device time goes: kernels from the JAX profiler")
    run_flags(p, "number of vmapped seeds")
    p.add_argument("--phase", default="train", help="rollout or train")
    p.add_argument("--repeats", type=int, default=3, help="unprofiled timed runs, best kept")
    p.add_argument("--runs", type=int, default=1, help="runs under the profiler")
    p.add_argument("--top", type=int, default=30, help="kernels listed")
    p.add_argument("--trace-dir", default="runs/profile", help="where the trace and the optimised HLO go")
    p.add_argument("--out", default="", metavar="FILE",
                   help="markdown file to append the tables to (default: print only)")
    p.set_defaults(func=run_profile)

    p = sub.add_parser("checkpoint", help="what a checkpoint costs a run: save(), the next epoch, the write")
    run_flags(p, "number of vmapped seeds")
    p.add_argument("--staging", default="host,device", help="comma-separated stagings to time (host, device, "
                   "auto; default host,device)")
    p.add_argument("--saves", type=int, default=2, help="saves timed per staging (default 2)")
    p.add_argument("--repeats", type=int, default=2, help="epochs without a save, best kept (default 2)")
    p.add_argument("--no-epoch", dest="epoch", action="store_false",
                   help="time the saves alone: no epoch compiled or run")
    p.add_argument("--dir", default="runs/speed-checkpoints", help="where the checkpoints are written (a new "
                   "directory, removed afterwards)")
    p.add_argument("--out", default="", metavar="FILE",
                   help="markdown file to append the table to (default: print only)")
    p.set_defaults(func=run_checkpoint)

    p = sub.add_parser("kernels", help="the critic's MLP alone: flax's layers against the fused kernels")
    p.add_argument("--seeds", type=int, default=5, help="seeds vmapped (default 5)")
    p.add_argument("--rows", type=int, default=4096, help="rows a seed (default 4096: meta_batch 16 x batch 256)")
    p.add_argument("--input", type=int, default=37, help="input width (default 37, cheetah-vel's Q input)")
    p.add_argument("--hidden", default="320,320,320", help="hidden widths, multiples of 64 (default 320,320,320)")
    p.add_argument("--dtype", default="bfloat16", help="compute dtype (default bfloat16)")
    p.add_argument("--matmul-precision", default="high", help="jax_default_matmul_precision (default high)")
    p.add_argument("--launch", default="64x4", metavar="ROWSxWARPS,...",
                   help="the fused kernels' launches to time, e.g. 64x4,128x8,128x16 (default 64x4, the trainer's)")
    p.add_argument("--calls", type=int, default=50, help="dependent calls a timed loop (default 50)")
    p.add_argument("--repeats", type=int, default=5, help="timed loops, best kept (default 5)")
    p.add_argument("--out", default="", metavar="FILE",
                   help="markdown file to append the table to (default: print only)")
    p.set_defaults(func=run_kernels)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    if args.func in (run_trainer, run_profile):
        # Their compile times are the point, so no persistent cache. JAX reads this flag when the process first
        # compiles anything (building an env does), so it is set here, before any work, not in the tool.
        jax.config.update("jax_enable_compilation_cache", False)
    try:
        return args.func(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

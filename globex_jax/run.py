"""The Python side of a run: set up, then watch the compiled epochs.

Seeds and sweep values are one leading batch axis R of the TrainState and of
`Hyper`; the epoch is `jit(vmap(epoch))`, compiled once ahead of time. Between
epochs Python only logs, checks for non-finite values and checkpoints.

With `devices` > 1 that run axis is sharded over the local devices: a 1-D mesh named `runs`, every
TrainState and Hyper leaf placed with NamedSharding(mesh, P("runs")), and the epoch one compiled program,
`jit(shard_map(vmap(epoch)))`, in which each device vmaps over its R / devices runs. The runs are
independent, so the program has no collectives; the epoch index is replicated. R must divide over the
devices (refused otherwise, before anything compiles: no padding runs).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import MetaEnv, compiler_options
from envs.registry import make_env
from globex_jax.algos import algorithm
from globex_jax.config import TRACED_FIELDS, Config, ConfigError, validate
from globex_jax.evaluate import summarize, summary_keys
from globex_jax.trainer import TrainState, is_eval_epoch

CHAIN_SUFFIX = "_chain"
# The metrics of the chained evaluation (eval_belief=chain), beside the epoch's own evaluation's (with
# success_rate_chain too where the env has a success flag: `summary_keys`).
CHAIN_KEYS = tuple(k + CHAIN_SUFFIX for k in ("adapt_return", "adapt_return_std", "explore_return"))


class NonFiniteError(RuntimeError):
    """A loss or parameter went NaN/inf; the message names the loss, the epoch and the run."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One member of the batch: a seed and the swept values it uses."""

    seed: int
    swept: tuple[tuple[str, float], ...] = ()

    def label(self) -> str:
        parts = [f"seed {self.seed}"] + [f"{k}={v:g}" for k, v in self.swept]
        return ", ".join(parts)

    def as_dict(self) -> dict:
        return {"seed": self.seed, **dict(self.swept)}


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",")]
    except ValueError:
        raise ConfigError(f"seeds: expected a comma-separated list of integers, got {text!r}") from None
    if not seeds or any(not 0 <= s < 2**32 for s in seeds):
        # jax.random.PRNGKey keeps 32 bits of a seed: 2**32 would silently give seed 0's run.
        raise ConfigError(f"seeds: expected integers in [0, 2**32), got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds: repeated seed in {text!r}")
    return seeds


def parse_sweep(items: list[str]) -> dict[str, list[float]]:
    """`field=v1,v2,...` strings -> {field: values}; only traced fields can be swept.

    `field1,field2=v1,v2,...` ties fields: they take the same value in every run (e.g. beta_g and beta_l swept
    together), keyed by "field1,field2". Separate --sweep items are crossed.
    """
    sweep: dict[str, list[float]] = {}
    seen: set[str] = set()
    for item in items:
        if "=" not in item:
            raise ConfigError(f"sweep: expected field=v1,v2,..., got {item!r}")
        group, _, vals = item.partition("=")
        fields = [f.strip() for f in group.split(",")]
        for field in fields:
            if field not in TRACED_FIELDS:
                known = {f.name for f in dataclasses.fields(Config)}
                what = "is static (it shapes the compiled program)" if field in known else "is not a config field"
                raise ConfigError(f"sweep: {field!r} {what}; sweepable fields: {', '.join(TRACED_FIELDS)}")
            if field in seen:
                raise ConfigError(f"sweep: {field!r} given twice")
            seen.add(field)
        name = ",".join(fields)
        try:
            values = [float(v) for v in vals.split(",")]
        except ValueError:
            raise ConfigError(f"sweep: {name} needs comma-separated numbers, got {vals!r}") from None
        if not values or any(not math.isfinite(v) for v in values):
            raise ConfigError(f"sweep: {name} needs finite numbers, got {vals!r}")
        if len(set(values)) != len(values):
            raise ConfigError(f"sweep: {name} repeats a value in {vals!r} (the runs would be identical)")
        sweep[name] = values
    return sweep


def sweep_fields(sweep: dict[str, list[float]]) -> list[str]:
    """Every swept field, tied groups split: {"beta_g,beta_l": ...} -> ["beta_g", "beta_l"]."""
    return [f for group in sweep for f in group.split(",")]


def make_specs(seeds: list[int], sweep: dict[str, list[float]]) -> list[RunSpec]:
    groups = list(sweep)
    combos = list(itertools.product(*(sweep[g] for g in groups))) if groups else [()]
    return [RunSpec(seed, tuple((f, v) for g, v in zip(groups, combo) for f in g.split(",")))
            for combo in combos for seed in seeds]


def available_host_memory() -> int:
    """Bytes of host memory available now (MemAvailable), or the total where /proc/meminfo is absent."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _gib(n: int) -> str:
    return f"{n / 2**30:.3g}"


class SeedKeys(NamedTuple):
    """The independent key streams of one seed: the task banks, the run (init, then the epochs), and the
    chained evaluation (eval_belief=chain), which runs beside the epochs and must not consume the run's keys."""

    tasks: jax.Array
    run: jax.Array
    chain: jax.Array


def seed_keys(seed: int) -> SeedKeys:
    """The three streams as one split of PRNGKey(seed). The task banks once took fold_in(PRNGKey(seed), 1)
    while init split PRNGKey(seed) itself; under threefry partitionable fold_in(k, i) == split(k, n)[i], so that
    was init's collection key, and the train and test keys were two training tasks' initial-episode keys.
    Siblings of one split share no key below them."""
    return SeedKeys(*jax.random.split(jax.random.PRNGKey(seed), 3))


RUNS = "runs"  # the mesh axis the stacked runs are sharded along


def _placed(tree, sharding=None):
    """ShapeDtypeStructs of `tree` placed with `sharding`; by default on the default device, committed to it."""
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def resolve_devices(text: str | int | None) -> int:
    """`--devices`: a positive number of local devices, or `all`; None is the default, 1 device.

    Raises ConfigError for anything else, or for more devices than this process can see."""
    available = jax.local_devices()
    if text is None:
        return 1
    if str(text).strip().lower() == "all":
        return len(available)
    try:
        n = int(text)
    except ValueError:
        raise ConfigError(f"devices: expected a positive number of devices or 'all', got {text!r}") from None
    if n < 1:
        raise ConfigError(f"devices: expected a positive number of devices or 'all', got {text!r}")
    if n > len(available):
        platform = available[0].platform
        hint = (" (a CPU shows as one device unless XLA_FLAGS=--xla_force_host_platform_device_count=N is set "
                "before jax starts)" if platform == "cpu" else "")
        raise ConfigError(f"devices: --devices {n} asks for more devices than the {len(available)} local "
                          f"{platform} device{'s' * (len(available) > 1)} available{hint}")
    return n


def check_divides(n_runs: int, devices: int) -> None:
    """The runs are sharded evenly: refuse a run count that does not divide over the devices."""
    if n_runs % devices:
        fits = [d for d in range(1, len(jax.local_devices()) + 1) if n_runs % d == 0]
        raise ConfigError(
            f"devices: {n_runs} run{'s' * (n_runs > 1)} (seeds x sweep values) cannot be split evenly over "
            f"--devices {devices}; pass a --devices that divides {n_runs} ({', '.join(map(str, fits))} here), or "
            f"a multiple of {devices} runs")


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


class Experiment:
    """Everything of one batched run that is fixed before the first epoch."""

    def __init__(self, cfg: Config, specs: list[RunSpec], env: MetaEnv | None = None,
                 sweep: dict[str, list[float]] | None = None, devices: int = 1):
        """sweep: the sweep the specs were made from (`parse_sweep`'s form, tied fields grouped); by default
        each swept field of the specs on its own. devices: local devices the runs are sharded over
        (`resolve_devices`); it must divide the number of runs."""
        self.env = env if env is not None else make_env(cfg.env, cfg.newton_loop)
        self.sweep = sweep if sweep is not None else {
            k: list(dict.fromkeys(dict(s.swept)[k] for s in specs)) for k, _ in specs[0].swept}
        validate(cfg, self.env)
        for spec in specs:
            validate(cfg.replace(**dict(spec.swept)), self.env)
        if not 1 <= devices <= len(jax.local_devices()):
            resolve_devices(devices)  # raises its message
        check_divides(len(specs), devices)
        jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
        self.cfg, self.specs = cfg, specs
        self.devices = devices
        # One device: the programs and placements of a run without sharding, unchanged. Several: the run axis
        # of every batched argument and result is split over a 1-D mesh, and the epoch index is replicated.
        self.mesh = None
        self.runs_sharding = self.replicated = None  # None: the default device, as jit places it
        if devices > 1:
            self.mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:devices]), (RUNS,))
            self.runs_sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec(RUNS))
            self.replicated = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec())
        # The algorithm's own trainer and traced hyperparameters, by name (globex_jax/algos).
        self.algorithm = algorithm(cfg.algo)
        self.trainer = self.algorithm.make_trainer(cfg, self.env)
        self.hyper = self._put(_stack([self.algorithm.hyper.from_config(cfg, dict(s.swept)) for s in specs]))
        self.trace_count = 0
        self._compiled: Callable | None = None
        self.compile_s = self.lower_s = self.startup_s = 0.0
        batched_epoch = self.over_runs(self.trainer.epoch, (0, 0, None))

        def epoch(states, hypers, epoch_idx):
            self.trace_count += 1  # a Python side effect: runs once per trace, never per call
            return batched_epoch(states, hypers, epoch_idx)

        self._epoch = self._jit(epoch, (0, 0, None), donate_argnums=0)
        self._init = self._jit(self.over_runs(self.trainer.init, (0, 0, 0)), (0, 0, 0))
        # eval_belief=chain: the chained evaluation is sequential over test tasks, so it is a program of its
        # own, run after each evaluation epoch's program (the epoch's own, reset, evaluation runs as always),
        # with keys from a stream of its own, so that it leaves the training and the reset metrics unchanged.
        self._chain = None
        if cfg.eval_belief == "chain":
            self.chain_keys = self._put(jnp.stack([seed_keys(s.seed).chain for s in specs]))
            self._chain = self._jit(self.over_runs(self._chained_summary, (0, 0, 0, None)), (0, 0, 0, None))
        self._chain_compiled: Callable | None = None

    def over_runs(self, fn: Callable, in_axes: tuple) -> Callable:
        """`fn` of one run, vmapped over the runs (arguments with axis 0; None: unbatched, shared by all).

        With several devices, shard_map over the mesh: each device vmaps over its share of the runs, so the
        program is the one-device program on R / devices runs, with no communication between devices."""
        batched = jax.vmap(fn, in_axes=in_axes)
        if self.mesh is None:
            return batched
        P = jax.sharding.PartitionSpec
        in_specs = tuple(P(RUNS) if a == 0 else P() for a in in_axes)
        return jax.shard_map(batched, mesh=self.mesh, in_specs=in_specs, out_specs=P(RUNS), check_vma=False)

    def _jit(self, fn: Callable, in_axes: tuple, **kw) -> Callable:
        """jit, with the run-axis sharding on the batched arguments and every result when sharded, and the
        compiler options the env's programs need (`envs.base.compiler_options`)."""
        kw.setdefault("compiler_options", compiler_options(self.env) or None)
        if self.mesh is None:
            return jax.jit(fn, **kw)
        shardings = tuple(self.runs_sharding if a == 0 else self.replicated for a in in_axes)
        return jax.jit(fn, in_shardings=shardings, out_shardings=self.runs_sharding, **kw)

    def _put(self, tree):
        """A stacked tree (leading axis: the runs) placed as the compiled programs take it."""
        return tree if self.mesh is None else jax.device_put(tree, self.runs_sharding)

    def placed(self, tree):
        """ShapeDtypeStructs of a stacked tree with the placement the compiled programs are lowered for."""
        return _placed(tree, self.runs_sharding)

    def _chained_summary(self, params, test_tasks, chain_key, epoch_idx):
        results = self.trainer.evaluate_chained(params, test_tasks, jax.random.fold_in(chain_key, epoch_idx))
        return summarize(results, CHAIN_SUFFIX)

    def _init_args(self):
        """Task banks are sampled on the host per seed with their own key; the rest of init is one jitted vmap."""
        cfg = self.cfg
        keys = [seed_keys(s.seed) for s in self.specs]
        banks = [self.env.task_banks(k.tasks, cfg.num_train_tasks, cfg.num_test_tasks) for k in keys]
        return jnp.stack([k.run for k in keys]), _stack([b[0] for b in banks]), _stack([b[1] for b in banks])

    def init_state(self) -> TrainState:
        return self._init(*self._init_args())

    def init_state_compiling(self) -> tuple[TrainState, float]:
        """init_state, with the epoch compiled alongside it; returns (states, init seconds).

        Init is traced first (its output shapes are what the epoch is lowered against); then a second thread
        compiles the epoch while this one lowers, compiles and runs init. XLA's compiles release the GIL, so
        the epoch's compile overlaps init's own and init's run on the device; only the two Python tracings
        take turns. The programs are the ones `init_state` and `compile` build, so the results are too. The
        init seconds end when the states are ready; `compile_s` and `lower_s` are the epoch's, timed in its
        thread, and `startup_s` the wall time until both are done."""
        import concurrent.futures

        t0 = time.perf_counter()
        args = self._init_args()
        traced = self._init.trace(*args)
        with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="compile-epoch") as pool:
            compiling = pool.submit(self.compile, traced.out_info)
            # (should init fail, leaving the block waits for the compile, then raises init's error)
            states = jax.block_until_ready(traced.lower().compile()(*args))
            init_s = time.perf_counter() - t0
            compiling.result()  # raises the compile's own error, if any
        self.startup_s = time.perf_counter() - t0
        return states, init_s

    def abstract_state(self) -> TrainState:
        """init_state's shapes, dtypes and placement, traced but not run: the target a checkpoint restores into."""
        return self.placed(jax.eval_shape(self._init, *self._init_args()))

    def state_bytes(self) -> int:
        """The stacked TrainState's size, from its shapes (traced, not run)."""
        import warnings

        with warnings.catch_warnings():  # a schedule too large to run warns of int64 indices; the check says more
            warnings.simplefilter("ignore")
            shapes = jax.eval_shape(self._init, *self._init_args())
        return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes))

    def check_memory(self) -> int:
        """Refuse a run whose state cannot fit, before anything compiles; returns the state's bytes (all runs).

        The state lives on the devices, each holding its R / devices runs, and each checkpoint copies all of it
        into host memory. On a GPU each device's limit is its allocator's `bytes_limit`; on the CPU the devices
        are host memory, which then holds the state and its copy.
        """
        need = self.state_bytes()
        per_device = need // self.devices
        devices = jax.local_devices()[:self.devices]
        device = devices[0]
        host = available_host_memory()
        n = len(self.specs)
        what = f"{n} run{'s' * (n > 1)} of this config"
        if device.platform == "cpu":
            if 2 * need > host:
                raise ConfigError(
                    f"memory: the training state of {what} takes about {_gib(need)} GiB, twice that with a "
                    f"checkpoint's host copy, and {_gib(host)} GiB of memory is available; shrink the schedule "
                    "(epochs, steps), the task counts or the number of runs")
        else:
            limits = [(d.memory_stats() or {}).get("bytes_limit") for d in devices]
            limits = [x for x in limits if x is not None]
            limit = min(limits) if limits else None
            if limit is not None and per_device > limit:
                share = (f"{_gib(per_device)} GiB on each of {self.devices} devices" if self.devices > 1
                         else f"{_gib(need)} GiB")
                more = ", or run it over more --devices" if self.devices < len(jax.local_devices()) else ""
                raise ConfigError(
                    f"memory: the training state of {what} takes about {share} and {device.device_kind} "
                    f"can hold {_gib(limit)} GiB; shrink the schedule (epochs, steps), the task counts or the "
                    f"number of runs{more}")
            if need > host:
                raise ConfigError(f"memory: a checkpoint of {what} needs about {_gib(need)} GiB of host memory "
                                  f"and {_gib(host)} GiB is available")
        return need

    def compile(self, states: TrainState) -> float:
        """Compile the epoch (and the chained evaluation) once, ahead of time. Returns the compile seconds.

        `lower_s` is the part of them spent tracing and lowering to StableHLO (in Python, and never cached); the
        rest is XLA's compile, or its read from the persistent compilation cache.
        """
        if self._compiled is None:
            t0 = time.perf_counter()

            def build(fn, *args):
                t = time.perf_counter()
                lowered = fn.lower(*args)
                self.lower_s += time.perf_counter() - t
                return lowered.compile()

            # Lowered against explicit placements, not the arrays' own: init's arrays are uncommitted and
            # restored ones committed, and the two lower to different programs with different float results.
            self._compiled = build(self._epoch, self.placed(states), self.hyper, jnp.int32(0))
            if self._chain is not None:
                self._chain_compiled = build(self._chain, self.placed(states.params), self.placed(states.test_tasks),
                                             self.chain_keys, jnp.int32(0))
            self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def epoch(self, states: TrainState, epoch_idx: int):
        """Run one compiled epoch with no implicit host transfers; returns (states, host metrics).

        With eval_belief=chain an evaluation epoch also runs the chained evaluation on the epoch's final
        parameters (those its own evaluation used), adding the *_chain metrics.
        """
        self.compile(states)
        ep = jax.device_put(np.int32(epoch_idx), self.replicated)
        with jax.transfer_guard("disallow"):
            states, metrics = self._compiled(states, self.hyper, ep)
            if self._chain is not None and is_eval_epoch(epoch_idx, self.cfg):
                chained = self._chain_compiled(states.params, states.test_tasks, self.chain_keys, ep)
                metrics = dict(metrics, **chained)
        # Wait in short sleeps rather than inside one blocking call, so that Python runs a signal handler
        # (an interrupted run's acknowledgement, or a second signal's stop) while the device works.
        while not all(x.is_ready() for x in jax.tree.leaves(metrics)):
            time.sleep(0.01)
        return states, jax.device_get(metrics)

    def check_finite(self, metrics: dict, epoch_idx: int) -> None:
        """Stop on the first non-finite loss (by gradient step, then update order) or parameter."""
        names = self.trainer.loss_names()
        for r, spec in enumerate(self.specs):
            steps = {n: int(metrics[f"nonfinite_step/{n}"][r]) for n in names}
            bad = [(s, names.index(n), n) for n, s in steps.items() if s >= 0]
            if bad:
                step, _, name = min(bad)
                raise NonFiniteError(
                    f"non-finite loss/{name} at epoch {epoch_idx + 1} (gradient step {step} of that epoch), "
                    f"run {spec.label()}"
                )
            if bool(metrics["nonfinite_params"][r]):
                raise NonFiniteError(f"non-finite parameters at epoch {epoch_idx + 1}, run {spec.label()}")

    def rows(self, metrics: dict, epoch_idx: int, wall_s: float) -> list[dict[str, Any]]:
        """One metrics row per run for an evaluated epoch (SPEC section 7 keys)."""
        if not bool(is_eval_epoch(epoch_idx, self.cfg)):
            return []
        out = []
        for r, spec in enumerate(self.specs):
            row: dict[str, Any] = {"epoch": epoch_idx + 1, **spec.as_dict()}
            row.update(
                env_steps=int(metrics["env_steps"][r]),
                grad_steps=int(metrics["grad_steps"][r]),
                wall_s=round(wall_s, 3),
                adapt_return=float(metrics["adapt_return"][r]),
                adapt_return_std=float(metrics["adapt_return_std"][r]),
                explore_return=float(metrics["explore_return"][r]),
            )
            if self.env.has_success:
                row["success_rate"] = float(metrics["success_rate"][r])
            if self._chain is not None:
                row.update({k: float(metrics[k][r]) for k in summary_keys(self.env, CHAIN_SUFFIX)})
            row.update({k: float(metrics[k][r]) for k in self.algorithm.extra_metrics})
            for name in self.trainer.loss_names():
                row[f"loss/{name}"] = float(metrics[f"loss/{name}"][r])
            row["evictions"] = int(metrics["evictions"][r])
            out.append(row)
        return out

    def finals(self, rows: list[dict[str, Any]]) -> dict[str, float]:
        """One run's final adapt_return and final performance (the mean over its last 10 evaluations, SPEC
        section 4) under the protocol eval_belief selects; under chain, each protocol's too, suffixed _reset
        and _chain (the epoch's own evaluation is the reset protocol's)."""

        def final(key):
            last10 = [row[key] for row in rows[-10:]]
            return dict(final_adapt_return=rows[-1][key], final_performance=sum(last10) / len(last10))

        if self._chain is None:
            return final("adapt_return")
        reset, chain = final("adapt_return"), final("adapt_return" + CHAIN_SUFFIX)
        return dict(chain, **{k + "_reset": v for k, v in reset.items()},
                    **{k + CHAIN_SUFFIX: v for k, v in chain.items()})

    def trajectories(self, states: TrainState, n_tasks: int = 4):
        """Evaluation rollouts of the first test tasks of run 0, for plots."""
        one = jax.tree.map(lambda x: x[0], states)
        n = min(n_tasks, self.cfg.num_test_tasks)
        tasks = jax.tree.map(lambda x: x[:n], one.test_tasks)
        res = jax.jit(self.trainer.evaluate, compiler_options=compiler_options(self.env) or None)(
            one.params, tasks, jax.random.PRNGKey(12345))
        return jax.device_get(res), jax.device_get(tasks)

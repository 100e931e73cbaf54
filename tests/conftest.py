"""Shared fixtures. Compiled functions are built once per session and reused by every test module."""

from __future__ import annotations

import os

# The persistent compilation cache lives outside the repo; CI starts with an empty one.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/globex-jax/xla"))

# The suite's programs compile with XLA's CPU backend at LLVM optimisation level 0: the same programs, compiled
# 2-3x faster (a tiny GLOBEX init and first epoch, empty cache, 2-core CPU: 68 s against 178 s), and at test sizes
# their run time is negligible. Set before jax starts, so that the workers the tests spawn inherit it too.
# GLOBEX_TEST_XLA_OPT=default keeps XLA's default. The learning test trains in a subprocess at the default
# level (tests/test_learning.py), where its gates were measured; `make demo` and every benchmark use the default.
TEST_XLA_FLAG = "--xla_backend_optimization_level=0"
if os.environ.get("GLOBEX_TEST_XLA_OPT", "0") != "default" and TEST_XLA_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + TEST_XLA_FLAG).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

from envs.registry import make_env  # noqa: E402
from globex_jax.config import Hyper, make_config  # noqa: E402
from globex_jax.run import seed_keys  # noqa: E402
from globex_jax.trainer import Trainer  # noqa: E402


def tiny_config(env_name="point-robot", algo="globex", **overrides):
    env = make_env(env_name)
    return make_config(env_name, algo, "tiny", overrides, episode_length=env.episode_length), env


def three_updates(**overrides):
    """(state, metrics) after three jitted GLOBEX (or `algo=`) updates of a tiny point-robot run from its initial
    state (key 0; update keys 10, 11, 12): what a speed option's tests compare with the option on and off."""
    cfg, env = tiny_config(**overrides)
    trainer = Trainer(cfg, env)
    key = jax.random.PRNGKey(0)
    train, test = env.task_banks(key, cfg.num_train_tasks, cfg.num_test_tasks)
    state = jax.jit(trainer.write)(jax.jit(trainer.init)(key, train, test))
    update, hyper = jax.jit(trainer.update), Hyper.from_config(cfg)
    for i in range(3):
        state, metrics = update(state, hyper, jax.random.PRNGKey(10 + i))
    return state, metrics


class TinySetup:
    """A tiny GLOBEX run on the point robot: trainer, jitted pieces and an initial state."""

    def __init__(self, algo="globex", **overrides):
        self.cfg, self.env = tiny_config(algo=algo, **overrides)
        self.trainer = Trainer(self.cfg, self.env)
        keys = seed_keys(0)  # as a run of seed 0 derives them (globex_jax/run.py)
        self.train_tasks, self.test_tasks = self.env.task_banks(
            keys.tasks, self.cfg.num_train_tasks, self.cfg.num_test_tasks
        )
        self.init_key = keys.run
        self.state = jax.jit(self.trainer.init)(keys.run, self.train_tasks, self.test_tasks)
        self.hyper = Hyper.from_config(self.cfg)
        self.update = jax.jit(self.trainer.update)
        self.write = jax.jit(self.trainer.write)  # writes the pending collection: init's is epoch 0's


@pytest.fixture(scope="session")
def tiny():
    return TinySetup()


# ---- smoke training of every MJX environment, in background workers ---------------------------------

# Two workers, one per core: their compiles overlap the rest of the suite and each other.
SMOKE_SPLIT = (
    ("humanoid-dir", "walker-rand-params", "cheetah-vel", "cheetah-vel-sparse"),
    ("ant-dir", "hopper-rand-params", "cheetah-dir", "cheetah-dir:fixed"),  # ENV:fixed: newton_loop=fixed
)
SMOKE_ENVS = tuple(name for group in SMOKE_SPLIT for name in group)


def start_worker(script: str, args, xla_flags: str = ""):
    """Run `script` (a path) with `args` in a subprocess with the repository on PYTHONPATH.

    stderr goes to a temporary file, not a pipe: a worker's warnings must not fill a pipe nobody reads until
    the end. Collect with `worker_results`.
    """
    import subprocess
    import sys
    import tempfile

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    if xla_flags:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla_flags).strip()
    err_file = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen([sys.executable, script, *args], cwd=root, env=env, stdout=subprocess.PIPE,
                            stderr=err_file, text=True)
    proc.err_file = err_file
    return proc


def worker_results(proc, timeout: float) -> dict:
    """Wait for a worker and merge the JSON objects it printed one per line; fail with its stderr if it failed."""
    import json

    out, _ = proc.communicate(timeout=timeout)
    if proc.returncode != 0:
        proc.err_file.seek(0)
        pytest.fail(f"worker {proc.args[1:]} exited {proc.returncode}:\n{proc.err_file.read()[-4000:]}")
    results = {}
    for line in out.splitlines():
        if line.startswith("{"):
            results.update(json.loads(line))
    return results


def stop_workers(procs) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session", autouse=True)
def smoke_worker(request):
    """Start tests/smoke_worker.py (two processes) when the session begins if a smoke-training test was selected.

    Their MJX compiles take minutes on a 2-core CPU; started first, they overlap the rest of the suite.
    """
    if not any(item.module.__name__.endswith("test_smoke_training") for item in request.session.items):
        yield None
        return
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "smoke_worker.py")
    # The tiny epoch's run time is negligible; a lower LLVM optimisation level shortens its compiles.
    procs = [start_worker(script, names, "--xla_backend_optimization_level=0") for names in SMOKE_SPLIT]
    yield procs
    stop_workers(procs)


def runs_at_eval_every(algo: str, epochs: int, everies=(1, 2)) -> dict:
    """{eval_every: (final states, per-epoch metrics)} of a tiny point-robot run of `algo`, seeds 0 and 1, for each
    eval_every of `everies`: the pair that the skipped-evaluation tests compare."""
    from globex_jax.run import Experiment, make_specs

    runs = {}
    for every in everies:
        cfg, env = tiny_config(algo=algo, eval_every=every, epochs=epochs)
        exp = Experiment(cfg, make_specs([0, 1], {}), env)
        states, metrics = exp.init_state(), []
        for e in range(cfg.epochs):
            states, m = exp.epoch(states, e)
            metrics.append(m)
        runs[every] = states, metrics
    return runs


def run_epochs(exp, epochs):
    """The metrics rows of `epochs` epochs of `exp` from a fresh state, each epoch checked for non-finite values."""
    states = exp.init_state()
    rows = []
    for e in range(epochs):
        states, m = exp.epoch(states, e)
        exp.check_finite(m, e)
        rows.extend(exp.rows(m, e, wall_s=0.0))
    return rows

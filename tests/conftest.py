"""Shared fixtures. Compiled functions are built once per session and reused by every test module."""

from __future__ import annotations

import os

# The persistent compilation cache lives outside the repo; CI starts with an empty one.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/globex-jax/xla"))

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

from envs.registry import make_env  # noqa: E402
from globex_jax.config import Hyper, make_config  # noqa: E402
from globex_jax.trainer import Trainer  # noqa: E402


def tiny_config(env_name="point-robot", algo="globex", **overrides):
    env = make_env(env_name)
    return make_config(env_name, algo, "tiny", overrides, episode_length=env.episode_length), env


class TinySetup:
    """A tiny GLOBEX run on the point robot: trainer, jitted pieces and an initial state."""

    def __init__(self, algo="globex", **overrides):
        self.cfg, self.env = tiny_config(algo=algo, **overrides)
        self.trainer = Trainer(self.cfg, self.env)
        key = jax.random.PRNGKey(0)
        self.train_tasks, self.test_tasks = self.env.task_banks(
            jax.random.fold_in(key, 1), self.cfg.num_train_tasks, self.cfg.num_test_tasks
        )
        self.state = jax.jit(self.trainer.init)(key, self.train_tasks, self.test_tasks)
        self.hyper = Hyper.from_config(self.cfg)
        self.update = jax.jit(self.trainer.update)
        self.collect = jax.jit(self.trainer.collect)


@pytest.fixture(scope="session")
def tiny():
    return TinySetup()

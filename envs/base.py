"""The MetaEnv interface shared by every meta-task environment.

A task is a pytree of parameters (a goal, a velocity, a direction, or a set of
model fields). Task banks carry a leading task axis, so selecting a task is an
index and vmapping over tasks is `jax.vmap`. The time limit and auto-reset are
the rollout's job, not the env's.
"""

from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

Task = Any


@struct.dataclass
class EnvState:
    """One environment state.

    obs: [obs_size]; reward: []; terminated: [] (bool, a real end, never a time limit).
    physics: env-specific simulator state (a pytree). info: extra per-step values.
    """

    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    physics: Any
    info: dict = struct.field(default_factory=dict)


class MetaEnv(abc.ABC):
    """A distribution of tasks with a shared state and action space.

    Subclasses set `name`, `obs_size`, `action_size`, `episode_length` (H) and
    `use_next_obs_in_context` (SPEC section 5).
    """

    name: str
    obs_size: int
    action_size: int
    episode_length: int
    use_next_obs_in_context: bool = False
    # cheetah-dir and ant-dir have a fixed set of tasks: test tasks are the training tasks.
    fixed_tasks: bool = False
    # False for envs that never terminate: the rollout then skips the auto-reset branch.
    can_terminate: bool = True
    # True for envs whose EnvState.info carries a per-step `success` flag (bool []; MetaWorld's): their
    # evaluation reports success_rate, and no other env's does.
    has_success: bool = False
    # XLA debug options (name, value) that the env's programs need on the CPU backend; `compiler_options`
    # gives them to every jit that compiles an env step.
    cpu_compiler_options: tuple[tuple[str, Any], ...] = ()

    @abc.abstractmethod
    def sample_tasks(self, key: jax.Array, n: int) -> Task:
        """n tasks stacked on a leading axis. Runs on the host, outside jit."""

    @abc.abstractmethod
    def reset(self, key: jax.Array, task: Task) -> EnvState:
        """A fresh episode of one task (unbatched)."""

    @abc.abstractmethod
    def step(self, state: EnvState, action: jax.Array, task: Task) -> EnvState:
        """One control step; action in [-1, 1]^action_size (unbatched)."""

    # The out-of-distribution task range, in words, for `sample_ood_tasks`; None: the env has none.
    ood_range: str | None = None

    def sample_ood_tasks(self, key: jax.Array, n: int) -> Task:
        """n tasks from outside the training distribution (README: "Out-of-distribution tasks")."""
        raise NotImplementedError(f"{self.name} has no out-of-distribution task range")

    def task_banks(self, key: jax.Array, num_train: int, num_test: int) -> tuple[Task, Task]:
        """Training and held-out test tasks, each sampled once per seed with its own key."""
        k_train, k_test = jax.random.split(key)
        return self.sample_tasks(k_train, num_train), self.sample_tasks(k_test, num_test)

    def task_position(self, state: EnvState) -> jax.Array:
        """A 2-D position used for trajectory plots (the first two obs by default)."""
        return state.obs[:2]


def compiler_options(env: MetaEnv) -> dict[str, Any]:
    """`jax.jit(..., compiler_options=...)` for programs that step `env`, on the default backend."""
    return dict(env.cpu_compiler_options) if jax.default_backend() == "cpu" else {}


def take_task(bank: Task, index: jax.Array) -> Task:
    """Select task(s) `index` (scalar or array) from a bank with a leading task axis."""
    return jax.tree.map(lambda x: jnp.take(x, index, axis=0), bank)


def num_tasks(bank: Task) -> int:
    return jax.tree.leaves(bank)[0].shape[0]

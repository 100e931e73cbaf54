"""Device ring buffers shaped [task, capacity, ...] and their sampling (SPEC section 3)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One stored step. Leading axes vary: [..., feature].

    prev_context is the predecessor's context c_{t-1} (zeros at an episode start),
    stored as a vector because ring buffers overwrite.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
    prev_context: jax.Array
    is_first: jax.Array


def context_vector(obs, action, reward, next_obs, use_next_obs: bool):
    """c = (s, a, r[, s']) along the last axis."""
    parts = [obs, action, reward[..., None]]
    if use_next_obs:
        parts.append(next_obs)
    return jnp.concatenate(parts, axis=-1)


def transition_context(t: Transition, use_next_obs: bool):
    return context_vector(t.obs, t.action, t.reward, t.next_obs, use_next_obs)


@struct.dataclass
class Buffer:
    data: Transition  # leaves [task, capacity, ...]
    count: jax.Array  # [task] int32: rows ever written (ring pointer = count % capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[1]

    def size(self):
        return jnp.minimum(self.count, self.capacity)


def empty_buffer(num_tasks: int, capacity: int, obs_size: int, action_size: int, context_size: int) -> Buffer:
    def z(*shape):
        return jnp.zeros((num_tasks, capacity, *shape), jnp.float32)

    data = Transition(
        obs=z(obs_size), action=z(action_size), reward=z(), next_obs=z(obs_size),
        terminal=z(), prev_context=z(context_size), is_first=z(),
    )
    return Buffer(data=data, count=jnp.zeros((num_tasks,), jnp.int32))


def insert(buf: Buffer, task: jax.Array, rows: Transition) -> tuple[Buffer, jax.Array]:
    """Append rows (leaves [n, ...]) to one task's ring. Returns (buffer, rows evicted)."""
    n = rows.reward.shape[0]
    cap = buf.capacity
    count = buf.count[task]
    idx = (count + jnp.arange(n)) % cap
    data = jax.tree.map(lambda d, r: d.at[task, idx].set(r), buf.data, rows)
    evicted = jnp.clip(count + n - cap, 0, n)
    return Buffer(data=data, count=buf.count.at[task].add(n)), evicted


def replace(buf: Buffer, task: jax.Array, rows: Transition) -> Buffer:
    """Replace one task's contents with rows (leaves [n, ...], n <= capacity)."""
    n = rows.reward.shape[0]
    data = jax.tree.map(lambda d, r: d.at[task, :n].set(r), buf.data, rows)
    return Buffer(data=data, count=buf.count.at[task].set(n))


def fill(buf: Buffer, rows: Transition) -> Buffer:
    """Write every task's first rows at once (leaves [task, n, ...]) into an empty buffer."""
    n = rows.reward.shape[1]
    data = jax.tree.map(lambda d, r: d.at[:, :n].set(r), buf.data, rows)
    return Buffer(data=data, count=jnp.full_like(buf.count, n))


def sample(buf: Buffer, key: jax.Array, tasks: jax.Array, n: int) -> Transition:
    """n rows per task, uniformly with replacement from the written rows. tasks: [M] -> leaves [M, n, ...]."""
    size = buf.size()[tasks]  # [M]
    u = jax.random.uniform(key, (tasks.shape[0], n))
    idx = jnp.minimum((u * size[:, None]).astype(jnp.int32), size[:, None] - 1)
    return jax.tree.map(lambda d: d[tasks[:, None], idx], buf.data)


def sample_rows(rows: Transition, key: jax.Array, n: int) -> Transition:
    """n rows uniformly with replacement from a flat batch (leaves [R, ...])."""
    R = rows.reward.shape[0]
    idx = jax.random.randint(key, (n,), 0, R)
    return jax.tree.map(lambda d: d[idx], rows)


def rl_capacity(initial_rows: int, rows_per_draw: int, epochs: int, tasks_per_epoch: int, num_tasks: int) -> int:
    """Per-task RL capacity from the step budget: the expected count plus 6 standard deviations.

    Task draws are Binomial(epochs * tasks_per_epoch, 1 / num_tasks).
    """
    draws = epochs * tasks_per_epoch
    p = 1.0 / num_tasks
    mean, std = draws * p, math.sqrt(draws * p * (1.0 - p))
    expected = min(draws, math.ceil(mean + 6.0 * std))
    return initial_rows + expected * rows_per_draw

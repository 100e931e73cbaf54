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
    prev_hidden [..., W] is the GRU local encoder's state h_{t-1} that the agent's z_l at this step came from
    (h_{-1} at an episode start), with the parameters that collected the row; None (no leaf) without a GRU.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
    prev_context: jax.Array
    is_first: jax.Array
    prev_hidden: jax.Array | None = None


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


def empty_buffer(num_tasks: int, capacity: int, obs_size: int, action_size: int, context_size: int,
                 hidden_size: int = 0) -> Buffer:
    """hidden_size: the width of prev_hidden (0: no GRU, no such leaf)."""

    def z(*shape):
        return jnp.zeros((num_tasks, capacity, *shape), jnp.float32)

    data = Transition(
        obs=z(obs_size), action=z(action_size), reward=z(), next_obs=z(obs_size),
        terminal=z(), prev_context=z(context_size), is_first=z(),
        prev_hidden=z(hidden_size) if hidden_size else None,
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


def sample_segments(buf: Buffer, key: jax.Array, tasks: jax.Array, k: int, length: int, episode_length: int
                    ) -> Transition:
    """k segments of `length` consecutive rows per task, each inside one episode slot.

    tasks: [M] -> leaves [M, k, length, ...].

    The buffer must hold whole slots of H = episode_length rows from row 0 (the context buffer always does: it
    is filled or replaced by whole slots), so slot j is rows [j H, (j + 1) H) and a slot starts an episode. A
    segment takes a slot uniformly with replacement from the written ones, then a start uniformly among the
    H - length + 1 that keep it inside the slot. An auto-reset inside a slot can fall inside a segment
    (is_first marks it).
    """
    H = episode_length
    slots = buf.size()[tasks] // H  # [M]
    k_slot, k_start = jax.random.split(key)
    u = jax.random.uniform(k_slot, (tasks.shape[0], k))
    slot = jnp.minimum((u * slots[:, None]).astype(jnp.int32), slots[:, None] - 1)
    offset = jax.random.randint(k_start, (tasks.shape[0], k), 0, H - length + 1)
    idx = (slot * H + offset)[..., None] + jnp.arange(length)  # [M, k, length]
    return jax.tree.map(lambda d: d[tasks[:, None, None], idx], buf.data)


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

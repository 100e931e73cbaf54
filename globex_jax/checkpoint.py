"""Orbax checkpoints of the complete stacked TrainState, with the host-side facts a resume needs.

Layout: RUN_DIR/checkpoints/<epoch>/ holds two items:
- `state`: the TrainState of every run (seeds x sweep) as the compiled epoch returned it: parameters,
  optimiser states, target V, replay buffers, task banks, RNG keys and counters;
- `meta`: JSON with the epoch, the wall clock spent so far, the config and runs that wrote it, and a SHA-256
  of the state's bytes.

Orbax writes a checkpoint into a temporary directory and renames it once complete, so a process killed while
saving leaves the previous checkpoint and a temporary directory that is never listed as a step (and is removed
at the next save). The digest covers what orbax does not check: tensorstore reads a flipped data byte back
without complaint.

A save stages the state and returns; the copy to host memory that is left, the digest and the write then run
on one background thread while the next epoch runs (on the H100 a synchronous save of the cheetah-vel state took
3.1 s, 6.5% of a run). One save is in flight at a time: the next save, and every read, waits for it first.
Staging (`staging`):
- `host`: the state is copied into host memory before save() returns (on the CPU backend each array's own copy,
  elsewhere one transfer of every array); the next epoch waits for that copy.
- `device`: the state is copied on the device (one compiled copy of every array, queued before the next epoch
  and as fast as device memory), and the background thread moves that copy to host memory and frees it, so the
  transfer overlaps the next epoch; it needs the state's size in free device memory once more.
- `auto`: `device` where the backend reports its memory and the copy fits beside the process's peak so far
  (`choose_staging`), else `host`.

A state sharded over several devices (`--devices`) is saved the same way: the host copy gathers every shard, so
the checkpoint holds global arrays with no record of the mesh, and a restore places them with the shardings of
the target it is given, on however many devices the resuming process uses.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from globex_jax.config import Config, ConfigError

CHECKPOINTS = "checkpoints"


class CheckpointError(ConfigError):
    """A checkpoint that is missing, unreadable, corrupt or written by another config."""


STAGINGS = ("auto", "host", "device")


def state_digest(states: Any) -> str:
    """SHA-256 over every leaf's bytes (C order), in tree order."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(states)):
        # the bytes as a uint8 view, not a tobytes() copy (which cost as much as the hash itself)
        h.update(np.ascontiguousarray(leaf).reshape(-1).view(np.uint8))
    return h.hexdigest()


def _check_staging(staging: str) -> None:
    if staging not in STAGINGS:
        raise ValueError(f"checkpoint staging: one of {', '.join(STAGINGS)}, got {staging!r}")


def choose_staging(staging: str, platform: str, stats: list[dict | None], per_device_bytes: int) -> str:
    """`host` or `device` for a save of a state taking `per_device_bytes` on each of the devices whose
    `memory_stats()` are `stats`. `auto` picks `device` off the CPU backend when every device reports its
    allocator's limit and the copy fits under 90% of it beside the process's peak so far (which includes an
    epoch's temporary buffers once one has run)."""
    _check_staging(staging)
    if staging != "auto":
        return staging
    if platform == "cpu" or not stats:
        return "host"
    for st in stats:
        if not st or "bytes_limit" not in st:
            return "host"
        peak = max(st.get("peak_bytes_in_use", 0), st.get("bytes_in_use", 0))
        if peak + per_device_bytes > 0.9 * st["bytes_limit"]:
            return "host"
    return "device"


def _per_device_bytes(states: Any) -> tuple[str, list, int]:
    """(platform, devices, the largest bytes any one device holds of `states`)."""
    held: dict = {}
    for leaf in jax.tree.leaves(states):
        if isinstance(leaf, jax.Array):
            shard = int(np.prod(leaf.sharding.shard_shape(leaf.shape), dtype=np.int64)) * leaf.dtype.itemsize
            for d in leaf.sharding.device_set:
                held[d] = held.get(d, 0) + shard
    if not held:
        return "cpu", [], 0
    devices = sorted(held, key=lambda d: d.id)
    return devices[0].platform, devices, max(held.values())


@jax.jit
def _device_copy(tree):
    return jax.tree.map(jnp.copy, tree)


@contextlib.contextmanager
def _reading(where: str, hint: str):
    """Any failure inside orbax or tensorstore becomes one short CheckpointError line.

    When one read of a damaged checkpoint fails, orbax closes its event loop while tensorstore's other reads are
    still in flight; their callbacks then print "Event loop is closed" tracebacks from tensorstore's threads, some
    after the error has been raised. They say nothing more than the error does, so they are dropped, for the rest
    of the process if the read failed.
    """
    previous = sys.unraisablehook

    def hook(unraisable):
        if not (isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed"):
            previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    except Exception as e:  # noqa: BLE001 - every way a read can fail is reported the same way
        text = " ".join(str(e).split())
        text = f"{type(e).__name__}: {text[:200]}{'...' if len(text) > 200 else ''}"
        raise CheckpointError(f"checkpoint: {where} could not be read ({text}){hint}") from None
    sys.unraisablehook = previous


def _shapes(tree: Any) -> dict[str, str]:
    """'path/to/leaf' -> 'dtype[shape]' for every array leaf."""
    def name(key) -> str:
        for attr in ("name", "key", "idx"):
            if hasattr(key, attr):
                return str(getattr(key, attr))
        return str(key)

    return {"/".join(name(k) for k in path): f"{np.dtype(leaf.dtype).name}{list(leaf.shape)}"
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _config_defaults() -> dict:
    """Config's field defaults as JSON would hold them (tuples as lists)."""
    return {f.name: list(f.default) if isinstance(f.default, tuple) else f.default
            for f in dataclasses.fields(Config) if f.default is not dataclasses.MISSING}


def _config_differences(expect: dict, meta: dict) -> list[str]:
    """What differs between the config and runs a checkpoint was written by and those of this process. A field
    the checkpoint's record lacks (it was written before the field existed) counts as the field's default, the
    behaviour from before it, as a config.json without it does."""
    if "config" not in meta or "runs" not in meta:
        return ["it has no config record (not written by experiments.train)"]
    defaults = _config_defaults()
    there = dict({k: v for k, v in defaults.items() if k in expect["config"]}, **meta["config"])
    here = expect["config"]
    out = [f"{k} {there.get(k)!r} there, {here.get(k)!r} here" for k in sorted(set(there) | set(here))
           if there.get(k) != here.get(k)]
    if meta["runs"] != expect["runs"]:
        out.append(f"runs {meta['runs']} there, {expect['runs']} here")
    return out


class Checkpoints:
    """Save and restore one run directory's checkpoints; pruned to `max_to_keep`."""

    def __init__(self, run_dir: str, max_to_keep: int, staging: str = "host"):
        _check_staging(staging)  # a bad name fails here, before any save
        self.staging = staging
        self.last_staging: str | None = None  # what the latest save used
        self.last_write_s: float | None = None  # the latest completed save's background time
        self.dir = os.path.abspath(os.path.join(run_dir, CHECKPOINTS))
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            # Orbax's own saves are synchronous: save() hands them to self._writer with a host copy of the
            # state, so that the next epoch may donate the state's device buffers.
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
            create=True,
        )
        handlers = dict(state=ocp.StandardCheckpointHandler(), meta=ocp.JsonCheckpointHandler())
        self._mgr = ocp.CheckpointManager(self.dir, options=options, item_handlers=handlers)
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="checkpoint")
        self._pending: Future | None = None

    def wait(self) -> None:
        """Block until the save in flight, if any, is complete; raise what it raised."""
        if self._pending is not None:
            try:
                self._pending.result()
            finally:
                self._pending = None

    def epochs(self) -> list[int]:
        """Epochs with a complete checkpoint, oldest first (after the save in flight)."""
        self.wait()
        return sorted(self._mgr.all_steps())

    def path(self, epoch: int) -> str:
        return os.path.join(self.dir, str(epoch))

    def save(self, epoch: int, states: Any, info: dict) -> None:
        """Checkpoint `states` after `epoch` (1-based) epochs; `info` needs `config`, `runs` and `wall_s`.

        Returns once `states` is staged (copied to host memory, or with `device` staging, a copy on the device
        queued), so that the caller may then donate or delete its arrays; the checkpoint is complete after the
        next `wait`, `save`, `epochs`, `meta`, `restore_latest` or `close`.
        """
        self.wait()
        platform, devices, per_device = _per_device_bytes(states)
        staging = choose_staging(self.staging, platform,
                                 [d.memory_stats() for d in devices] if self.staging == "auto" else [], per_device)
        self.last_staging = staging
        if staging == "device":
            staged = _device_copy(states)  # queued before the next epoch, which may then donate `states`

            def to_host():
                host = jax.device_get(staged)
                if platform != "cpu":  # fresh host arrays: the device copy is done with (on the CPU they are
                    for leaf in jax.tree.leaves(staged):  # views of it, kept alive by this closure)
                        leaf.delete()
                return host
        else:
            if platform == "cpu":
                # Each array's own copy: on the CPU backend np.asarray is a view of the device buffer, and while
                # a view lives the next epoch cannot donate that buffer (its values stay as they were, so XLA
                # copies).
                host = jax.tree.map(lambda x: np.array(x, copy=True), states)
            else:
                host = jax.device_get(states)  # every transfer started at once; fresh host arrays

            def to_host():
                return host

        def write() -> None:
            t0 = time.perf_counter()
            host = to_host()
            meta = dict(info, epoch=epoch, digest=state_digest(host))
            self._mgr.save(epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(host),
                                                          meta=ocp.args.JsonSave(meta)))
            self.last_write_s = time.perf_counter() - t0

        self._pending = self._writer.submit(write)

    def meta(self, epoch: int) -> dict:
        """The JSON record saved with the checkpoint of `epoch`."""
        self.wait()
        return self._mgr.restore(epoch, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta

    def restore_latest(self, abstract: Callable[[], Any], expect: dict) -> tuple[Any, dict]:
        """The latest complete checkpoint, checked against `expect` (config and runs) and its digest.

        abstract: returns the TrainState's ShapeDtypeStructs (with shardings) to restore into; called only
        once the checkpoint's record matches, since tracing it takes a while.
        Returns (states, meta). Raises CheckpointError with a one-line message.
        """
        epochs = self.epochs()
        if not epochs:
            raise CheckpointError(f"checkpoint: no complete checkpoint in {self.dir}; the run stopped before "
                                  "its first one, so start it again with --overwrite")
        epoch = epochs[-1]
        where = self.path(epoch)
        hint = f"; delete {where} to resume from epoch {epochs[-2]}" if len(epochs) > 1 else ""
        with _reading(where, hint):
            meta = self.meta(epoch)
        diff = _config_differences(expect, meta)
        if diff:
            raise CheckpointError(f"checkpoint: {where} was written by a different config: {'; '.join(diff)}")
        with _reading(where, hint):
            stored = _shapes(self._mgr.item_metadata(epoch)["state"].tree)
        # Orbax would cast a stored array to the requested dtype without a word; require an exact match.
        target = abstract()
        wanted = _shapes(target)
        for name in sorted(set(stored) | set(wanted)):
            if stored.get(name) != wanted.get(name):
                raise CheckpointError(f"checkpoint: {where} holds {name} as {stored.get(name, 'nothing')}, this "
                                      f"config builds {wanted.get(name, 'nothing')}")
        with _reading(where, hint):
            states = self._mgr.restore(epoch, args=ocp.args.Composite(state=ocp.args.StandardRestore(target))).state
        if state_digest(states) != meta.get("digest"):
            raise CheckpointError(f"checkpoint: {where} is corrupt: its arrays do not match the digest saved "
                                  f"with them{hint}")
        return states, meta

    def close(self) -> None:
        """Finish the save in flight, then release the manager (raising what the save raised)."""
        try:
            self.wait()
        finally:
            self._writer.shutdown()
            self._mgr.close()

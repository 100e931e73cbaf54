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

A save copies the state into host memory and returns; the digest and the write then run on one background
thread while the next epoch runs (on the H100 a synchronous save of the cheetah-vel state took 3.1 s, 6.5% of a
run). One save is in flight at a time: the next save, and every read, waits for it first.

A state sharded over several devices (`--devices`) is saved the same way: the host copy gathers every shard, so
the checkpoint holds global arrays with no record of the mesh, and a restore places them with the shardings of
the target it is given, on however many devices the resuming process uses.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable

import jax
import numpy as np
import orbax.checkpoint as ocp

from globex_jax.config import ConfigError

CHECKPOINTS = "checkpoints"


class CheckpointError(ConfigError):
    """A checkpoint that is missing, unreadable, corrupt or written by another config."""


def state_digest(states: Any) -> str:
    """SHA-256 over every leaf's bytes, in tree order."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(states)):
        h.update(np.ascontiguousarray(leaf).tobytes())
    return h.hexdigest()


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


def _config_differences(expect: dict, meta: dict) -> list[str]:
    if "config" not in meta or "runs" not in meta:
        return ["it has no config record (not written by experiments.train)"]
    there, here = meta["config"], expect["config"]
    out = [f"{k} {there.get(k)!r} there, {here.get(k)!r} here" for k in sorted(set(there) | set(here))
           if there.get(k) != here.get(k)]
    if meta["runs"] != expect["runs"]:
        out.append(f"runs {meta['runs']} there, {expect['runs']} here")
    return out


class Checkpoints:
    """Save and restore one run directory's checkpoints; pruned to `max_to_keep`."""

    def __init__(self, run_dir: str, max_to_keep: int):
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

        Returns once `states` is copied to host memory (the caller may then donate or delete its arrays); the
        checkpoint is complete after the next `wait`, `save`, `epochs`, `meta`, `restore_latest` or `close`.
        """
        self.wait()
        # Each array's own copy. On the CPU backend np.asarray would be a view of the device buffer, and while a
        # view lives the next epoch cannot donate that buffer (its values stay as they were, so XLA copies).
        host = jax.tree.map(lambda x: np.array(x, copy=True), states)

        def write() -> None:
            meta = dict(info, epoch=epoch, digest=state_digest(host))
            self._mgr.save(epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(host),
                                                          meta=ocp.args.JsonSave(meta)))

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

"""A run directory's host-side guards: one writer at a time, and an --out that can be written.

The lock is an advisory `fcntl.flock` on RUN/.lock, held for the life of the process that trains into RUN.
The kernel drops it when that process exits, however it exits, so a lock left by a dead process is free:
the next run takes it over and writes its own PID into the file. The PID in the file only names the holder in
the message of a run that is refused.
"""

from __future__ import annotations

import fcntl
import os
import shutil

from globex_jax.config import ConfigError

LOCK = ".lock"


def check_writable(out: str) -> None:
    """Refuse an --out that cannot become a run directory, before anything is created."""
    if not out:
        raise ConfigError("out: --out needs a directory name")
    if os.path.exists(out) and not os.path.isdir(out):
        raise ConfigError(f"out: {out} exists and is not a directory")
    parent = os.path.abspath(out)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ConfigError(f"out: {out} cannot be created: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"out: {out} cannot be written: no write permission on {parent}")


class RunDirLock:
    """Holds RUN/.lock for one process; `acquire` refuses (ConfigError naming the PID) while another holds it."""

    def __init__(self, run_dir: str):
        self.run_dir = run_dir
        self.path = os.path.join(run_dir, LOCK)
        self._fd: int | None = None

    def acquire(self, create: bool) -> RunDirLock:
        """Take the lock; with `create`, make the directory first (the caller checked it can be made)."""
        if create:
            try:
                os.makedirs(self.run_dir, exist_ok=True)
            except OSError as e:
                raise ConfigError(f"out: {self.run_dir} cannot be created ({e.strerror})") from None
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ConfigError(f"out: {self.run_dir} is in use by another run (PID {holder}, lock {self.path}); "
                              "wait for it to finish or stop it first") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        os.fsync(fd)
        self._fd = fd
        return self

    def clear_contents(self) -> None:
        """Remove everything in the run directory but the lock (for --overwrite, with the lock held)."""
        assert self._fd is not None, "clear_contents needs the lock"
        for name in os.listdir(self.run_dir):
            if name == LOCK:
                continue
            path = os.path.join(self.run_dir, name)
            if os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path)
            else:
                os.remove(path)

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunDirLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def contents(run_dir: str) -> list[str]:
    """The run directory's entries, the lock file left out."""
    if not os.path.isdir(run_dir):
        return []
    return sorted(n for n in os.listdir(run_dir) if n != LOCK)

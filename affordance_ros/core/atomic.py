"""Atomic file writes: a reader, or a crash mid-write, never sees a half-written file.

Everything is written to a temporary file in the target's directory (same filesystem),
flushed, fsynced and renamed over the target with ``os.replace``, then the directory is
fsynced (best effort) so the rename itself survives a power loss; on any error the
temporary file is removed and the old target, if any, is left untouched.

The file gets the mode a plain ``open(path, "w")`` would leave: an existing target's mode,
else ``0o666 & ~umask`` (``mkstemp`` alone would make every file 0600, unreadable to a node
running as another user).
"""

from __future__ import annotations

import os
import stat
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from ..errors import AffordanceError

#: Where Linux (4.7+) reports the umask without changing it.
_PROC_STATUS = "/proc/self/status"
_umask_lock = threading.Lock()


def current_umask() -> int:
    """The process umask, read from /proc when possible: ``os.umask`` can only be read by
    setting it, which briefly changes it for every thread."""
    try:
        with open(_PROC_STATUS, encoding="ascii") as handle:
            for line in handle:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _umask_lock:
        mask = os.umask(0o077)
        os.umask(mask)
    return mask


def _new_file_mode(path: Path) -> int:
    """The mode ``open(path, "w")`` would give: the existing file's, else 0o666 & ~umask."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode) & 0o777
    except FileNotFoundError:
        return 0o666 & ~current_umask()


def _fsync_dir(directory: Path) -> None:
    """Persist a rename in ``directory``; best effort (some filesystems refuse it)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path to write; fsynced and renamed over ``path`` when the block
    succeeds. Whatever the block opens on it must be closed by the end of the block."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = _new_file_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        # Reopened: the writer may have replaced the file (safetensors' save_file does, as
        # a new 0600 file), so the mode is set on what will be renamed, not on mkstemp's.
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fchmod(fd, mode)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs) -> Iterator[IO]:
    """Open a temporary file for writing; closed, then fsynced and renamed over ``path``
    by :func:`atomic_path`."""
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as handle:
        yield handle


def write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_open(path, "wb") as handle:
        handle.write(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    with atomic_open(path, "w", encoding="utf-8") as handle:
        handle.write(text)
    return Path(path)


class BusyError(AffordanceError, OSError):
    """Another process holds the lock of ``path`` (:func:`exclusive` with ``wait=False``)."""

    def __init__(self, path: str | Path) -> None:
        super().__init__(f"{path}: in use by another process")
        self.path = Path(path)


@contextmanager
def exclusive(path: str | Path, wait: bool = True) -> Iterator[None]:
    """Hold an advisory lock on ``<path>.lock`` (created beside it) for a read-modify-write
    of ``path``: two writers that each rewrite the whole file would otherwise lose each
    other's rows. ``wait=False``: a BusyError at once where another process holds it. Where
    the platform has no ``fcntl`` it does not lock."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    lock = Path(f"{path}.lock")
    with open(lock, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BusyError(path) from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)

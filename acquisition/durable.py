"""Writes that survive a crash or a pulled cable: a reader sees the old file or the new one,
never half of it (temp file, fsync, rename, fsync of the directory). A write that fails (a full
disk, an I/O error, no permission) leaves no temp file behind and raises :class:`StorageError`
naming the file and the fix; what was written before stays as it was.

Every file the station writes goes through :func:`atomic_write` (or :func:`written_by` for a
library that writes to a path itself), which makes it the one place where the simulated bench's
write faults (:func:`write_faults`) are met.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from .errors import StorageError

__all__ = ["atomic_write", "unfinished_writes", "written_by", "write_faults"]

_FIXES = {errno.ENOSPC: "the disk is full: free some space",
          errno.EDQUOT: "the disk quota is spent: free some space",
          errno.EIO: "the disk or its connection failed: check it (dmesg) before going on",
          errno.EROFS: "the file system is read-only: choose a writable directory",
          errno.EACCES: "no permission to write there: choose another directory"}
_fault_source: Callable[[Path], OSError | None] | None = None


def _temp_path(path: Path) -> Path:
    """Where :func:`atomic_write` writes ``path`` before renaming it in (``.NAME.PID.tmp``)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def unfinished_writes(directory: Path) -> list[Path]:
    """The temp files of :func:`atomic_write` in ``directory``: where no writer is running,
    each was left by one that died between writing it and renaming it in."""
    return sorted(Path(directory).glob(".*.*.tmp"))


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never half."""
    path = Path(path)
    tmp = _temp_path(path)
    try:
        with open(tmp, "wb") as fh:
            fault = _fault_source(path) if _fault_source is not None else None
            if fault is not None:
                raise fault
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise _storage_error(path, exc) from exc


def written_by(path: Path, write: Callable[[Path], object], suffix: str = "") -> None:
    """Atomically write what ``write(temporary path)`` writes (a library that takes a path:
    trimesh, OCP); ``suffix`` is the temporary file's extension, which some of them
    read the format from."""
    path = Path(path)
    try:
        with tempfile.TemporaryDirectory(prefix="scan2model-") as tmp:
            tmp_path = Path(tmp) / f"out{suffix or path.suffix}"
            write(tmp_path)
            data = tmp_path.read_bytes()
    except OSError as exc:
        raise _storage_error(path, exc) from exc
    atomic_write(path, data)


def _storage_error(path: Path, exc: OSError) -> StorageError:
    """``exc`` (from writing ``path``) as a one-line :class:`StorageError` with its fix."""
    fix = _FIXES.get(exc.errno, "check the disk and the directory")
    name = errno.errorcode.get(exc.errno, "") if exc.errno else ""
    return StorageError(f"cannot write {path}: {exc.strerror or exc}{f' [{name}]' if name else ''}"
                        f"; {fix}; nothing written before is lost (a scan continues with --resume)")


@contextlib.contextmanager
def write_faults(source: Callable[[Path], OSError | None]):
    """While inside, every :func:`atomic_write` first asks ``source(path)`` for an error to
    meet (a simulated full disk or I/O error: the simulated bench's fault schedule)."""
    global _fault_source
    previous, _fault_source = _fault_source, source
    try:
        yield
    finally:
        _fault_source = previous

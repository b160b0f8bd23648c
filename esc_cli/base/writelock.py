"""One writer per partial directory: an advisory lock (``fcntl.flock``) on ``writer.lock``
inside it, taken by :meth:`esc_cli.base.writer.ArtifactWriter.begin` before anything in
the directory is read or removed.

A second esc process that would write the same artifact (``esc study run`` started twice,
or the same ``esc finetune --out`` in two terminals) is refused with one line naming the
process that holds it, instead of both writing one checkpoint. The kernel drops the lock
when its process ends, however it ends (SIGKILL included), so a stopped run is resumable at
once: nothing stale is left to clean up. Within one process a held lock is taken again
freely (a stage interrupted and resumed in the same process, as the tests do).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_NAME = "writer.lock"  # never listed in a manifest: removed before the commit hashes files
_held: dict[Path, int] = {}  # partial directory (resolved) -> the open, locked file


class LockedByAnother(Exception):
    """The partial directory is being written by the live process ``pid`` (None: unknown)."""

    def __init__(self, pid: int | None):
        super().__init__(pid)
        self.pid = pid


def _read_pid(fd: int) -> int | None:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 32).decode(errors="replace").strip()
    return int(text) if text.isdigit() else None


def acquire(partial: Path) -> None:
    """Lock ``partial`` (created if missing) for this process; LockedByAnother if a live
    process holds it."""
    key = partial.resolve()
    if key in _held:
        return
    partial.mkdir(parents=True, exist_ok=True)
    fd = os.open(partial / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _read_pid(fd)
        os.close(fd)
        raise LockedByAnother(pid) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _held[key] = fd


def release(partial: Path) -> None:
    """Drop this process's lock on ``partial`` (nothing if it holds none)."""
    fd = _held.pop(partial.resolve(), None)
    if fd is not None:
        os.close(fd)


def holder(partial: Path) -> int | None:
    """The pid of the live process writing ``partial`` (0 if its pid is unknown), or None
    if no process holds it; this process counts as one."""
    if partial.resolve() in _held:
        return os.getpid()
    try:
        fd = os.open(partial / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return None  # nobody holds it exclusively
    except BlockingIOError:
        return _read_pid(fd) or 0
    finally:
        os.close(fd)

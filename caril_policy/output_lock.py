"""One writer per output: an advisory lock file beside it (``<output>.lock``), held while the process lives.

The lock is ``flock``'s, so the kernel releases it however the process ends (a kill included); the file is
removed when the holder exits normally, and a file left by a killed holder is simply locked again.
"""

from __future__ import annotations

import atexit
import fcntl
import os
from pathlib import Path

_HELD: dict[Path, int] = {}  # lock file -> descriptor, for the life of the process


class OutputLockedError(RuntimeError):
    """Another process holds the output's lock; ``pid`` is the holder's (``None`` when it could not be read)."""

    def __init__(self, output: Path, pid: int | None):
        super().__init__(f"{output} is being written by another process (pid {pid})")
        self.output, self.pid = output, pid


def lock_path(output: Path) -> Path:
    return Path(output).with_name(Path(output).name + ".lock")


def lock_output(output: Path) -> None:
    """Hold ``output``'s lock until this process exits, or raise :class:`OutputLockedError`."""
    path = lock_path(output)
    if path in _HELD:
        return
    if not path.parent.exists():  # (a parent that is a regular file fails below, naming the path)
        path.parent.mkdir(parents=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.read(fd, 32).decode(errors="replace").strip()
            os.close(fd)
            raise OutputLockedError(Path(output), int(pid) if pid.isdigit() else None) from None
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:  # else the previous holder removed the file between our open and flock: take the new one
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _HELD[path] = fd
    atexit.register(_release, path)


def unlock_output(output: Path) -> None:
    """Let go of ``output``'s lock (and remove its file) if this process holds it."""
    _release(lock_path(output))


def _release(path: Path) -> None:
    fd = _HELD.pop(path, None)
    if fd is None:
        return
    path.unlink(missing_ok=True)  # still ours: removed before the lock goes with the descriptor
    os.close(fd)

"""One run at a time per run folder: ``RUN/.lock``.

The lock is an operating-system file lock (``flock`` on POSIX, ``msvcrt.locking`` on Windows)
taken without waiting on ``RUN/.lock``: the kernel grants it to one process only, even when two
start in the same instant, and releases it when its holder exits or is killed, so a dead run
never leaves a stale lock behind and no process liveness has to be guessed (``os.kill(pid, 0)``
is no probe on Windows, where signal 0 is CTRL_C_EVENT). The file itself stays (deleting a
lock file while others may have it open lets two processes lock two different files); while
held it names its holder as ``pid@host`` for the error message. On network filesystems the
lock is as good as the filesystem's own locking (NFSv4 and Lustre support it).
"""
from __future__ import annotations

import os
import socket
from pathlib import Path

from .errors import RunError

LOCK = ".lock"


def _try_lock(fd: int) -> bool:
    if os.name == "nt":  # pragma: no cover - exercised on Windows only
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _unlock(fd: int) -> None:
    if os.name == "nt":  # pragma: no cover
        import msvcrt

        os.lseek(fd, 0, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
        return
    import fcntl

    fcntl.flock(fd, fcntl.LOCK_UN)


class RunLock:
    """``with RunLock(run):`` holds the folder for this process; released on exit (or death)."""

    def __init__(self, run: Path):
        self.path = Path(run) / LOCK
        self.fd: int | None = None

    def __enter__(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_symlink():  # where O_NOFOLLOW is missing (Windows) this check stands alone
            raise RunError(f"{self.path} is a symbolic link; a run folder's files are never followed elsewhere: "
                           "remove the link (or give another --out)")
        try:  # never through a link: truncating the lock would truncate the file it points to
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        except OSError as exc:
            if not self.path.is_symlink():
                raise
            raise RunError(f"{self.path} is a symbolic link; a run folder's files are never followed elsewhere: "
                           "remove the link (or give another --out)") from exc
        if not _try_lock(fd):
            try:
                owner = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            except OSError:  # Windows locks are mandatory: the holder's byte cannot be read
                owner = "another process"
            os.close(fd)
            raise RunError(f"{self.path.parent} is in use by another run ({owner}); wait for it or use another --out")
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}@{socket.gethostname()}".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            os.ftruncate(self.fd, 0)
            _unlock(self.fd)
            os.close(self.fd)
            self.fd = None

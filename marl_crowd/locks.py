"""Locks between processes that say who holds them: a run folder being trained in, a sweep's cell.

A lock is a file holding the holder's pid, locked with ``flock``: the kernel drops the lock when
its process ends, however it ends (``kill -9`` included), so a lock left by a dead process is
free to take at once, and two processes taking over the same leftover file cannot both get it
(a pid written with ``O_EXCL`` cannot offer that: deciding that its process is dead and replacing
the file are two steps another process can come between, and a reused pid keeps it forever).
"""

from __future__ import annotations

import fcntl
import os
import re


class LockedError(FileExistsError):
    """A lock another live process holds; ``holder`` is its pid (None when it cannot be read)."""

    def __init__(self, message: str, holder: int | None) -> None:
        super().__init__(message)
        self.holder = holder


class FileLock:
    """An exclusive lock on ``path`` for this process, taken with :meth:`acquire`, never waited for."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self._fd: int | None = None

    def acquire(self) -> int | None:
        """Take the lock and write this process's pid into the file. Returns None when taken, else
        the holder's pid (0 when the holder has not written it yet)."""
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_pid(fd)
                os.close(fd)
                return holder
            if _same_file(fd, self.path):
                break
            os.close(fd)  # its holder removed the file while we opened it: lock the one there now
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return None

    def release(self) -> None:
        """Drop the lock (and its file) if this process holds it."""
        if self._fd is None:
            return
        os.remove(self.path)  # removed before it is unlocked, so a process waiting on it sees a new file
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None


def _read_pid(fd: int) -> int:
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return int(text) if text.isdigit() else 0


def _same_file(fd: int, path: str) -> bool:
    try:
        return os.stat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (another user's process counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_TEMPORARY = re.compile(r"\.tmp(\d+)$")  # marl_crowd.policies.files.temporary_path: <file>.tmp<pid>


def remove_stale_temporaries(folder: str) -> list[str]:
    """Remove the temporaries of atomic writes (``<file>.tmp<pid>``) in ``folder`` whose process
    is gone (killed while it wrote them); returns their paths."""
    removed = []
    for name in sorted(os.listdir(folder)):
        match = _TEMPORARY.search(name)
        path = os.path.join(folder, name)
        if match and int(match.group(1)) != os.getpid() and not pid_alive(int(match.group(1))) and os.path.isfile(path):
            os.remove(path)
            removed.append(path)
    return removed

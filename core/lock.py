"""One writer per folder: an exclusive `fcntl.flock` on a file inside it, held while the writer lives.

The kernel drops the lock when its holder exits, however it exits (a crash, SIGKILL, a node's job killed by
SLURM), so a lock is never stale: a requeued job finds it free once the first attempt is gone, and refused
while that attempt is still writing. The file records who holds it (host, PID, start time, SLURM job) so that
a refused writer can name the holder; the record is only read, never trusted for the locking itself.
On network file systems flock works across nodes on NFSv4 (Linux emulates it with POSIX locks) and on
Lustre mounted with `-o flock`.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path

from core.cli import UserError


class Busy(UserError):
    """The folder's lock is held; the message names the holder."""


def describe(holder: dict) -> str:
    """`host h, PID 12, started 2025-01-01T10:00:00+0000, SLURM job 77` from a lock file's record."""
    if not holder:
        return "a process that has not recorded itself yet"
    parts = [f"host {holder.get('host', '?')}", f"PID {holder.get('pid', '?')}",
             f"started {holder.get('started', '?')}"]
    if holder.get("slurm_job"):
        parts.append(f"SLURM job {holder['slurm_job']}")
    return ", ".join(parts)


def read_holder(path: str | Path) -> dict:
    try:
        holder = json.loads(Path(path).read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


class FolderLock:
    """`FolderLock(folder).acquire()` takes `folder/name` or raises Busy; `release()` (or exiting) frees it."""

    def __init__(self, folder: str | Path, name: str = "run.lock"):
        self.path = Path(folder) / name
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise Busy(describe(read_holder(self.path))) from None
        holder = dict(host=socket.gethostname(), pid=os.getpid(), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                      slurm_job=os.environ.get("SLURM_JOB_ID"))
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
        self._fd = fd
        return self

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:  # noqa: BLE001 - at interpreter exit; the kernel frees the lock with the process anyway
            pass

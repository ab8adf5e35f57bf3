"""Exclusive OS file locks: one writer per run, one creator per new SQLite store.

`FileLock` is ``fcntl.flock`` on a file that is never deleted (deleting it would let two
processes lock two different files of one name). The kernel drops the lock when its holder
exits in any way, kill -9 included, so a lock is never stale: "the lock is free" means "no live
process is writing this run". The holder writes its pid and host into the file so that a
refused process can say who holds it. flock works across processes of one host and on local
file systems; on NFS it depends on the server (Linux clients map it to POSIX locks).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path


class LockBusy(RuntimeError):
    """Another live process holds the lock."""

    def __init__(self, path: Path, holder: str) -> None:
        super().__init__(f"{path} is held by {holder}")
        self.path = path
        self.holder = holder


class FileLock:
    """An exclusive lock on ``path`` (created if missing); re-entrant neither across nor within processes."""

    POLL_S = 0.05

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self, timeout_s: float | None = 0.0) -> FileLock:
        """Take the lock: try once (``timeout_s=0``), wait up to ``timeout_s`` or forever (None).

        Raises `LockBusy` naming the holder when it stays taken, ``OSError`` when the file
        cannot be created (e.g. a read-only folder).
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if deadline is not None and time.monotonic() >= deadline:
                    os.close(fd)
                    raise LockBusy(self.path, self.holder()) from None
                time.sleep(self.POLL_S)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the last descriptor drops the flock
            self._fd = None

    def holder(self) -> str:
        """ "pid N, host H" of the process that last took the lock (best effort)."""
        try:
            info = json.loads(self.path.read_text(encoding="utf-8"))
            return f"pid {info['pid']}, host {info['host']}"
        except (OSError, ValueError, KeyError, TypeError):
            return "another process (pid unknown)"

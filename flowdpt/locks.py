"""One writer per directory: an advisory ``flock`` on ``DIR/.flowdpt.lock``, which the kernel drops however its
holder exits (a killed run never leaves a directory locked); the file names the holder for the error message.
Re-entrant within a process (``flowdpt reproduce`` collects and trains in one). flock is unreliable on some
network file systems; sharded runs write disjoint directories."""
from __future__ import annotations

import fcntl
import json
import os
import socket
import stat
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .atomic import open_nofollow, refuse_symlink
from .errors import FlowDPTError

LOCK_FILE = ".flowdpt.lock"
_held: dict[str, int] = {}  # lock path -> depth, for re-entry within this process


def _open_lock(path: Path) -> int:
    """Open (or create) the lock file without following a symbolic link: a downloaded lock file pointing at
    one of the user's files must not get it truncated."""
    fd = open_nofollow(path, os.O_RDWR | os.O_CREAT, 0o644, "the lock file")
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise FlowDPTError(f"{path}: the lock file is not a regular file; remove it and rerun")
    return fd


@contextmanager
def exclusive(directory: str | Path, what: str) -> Iterator[None]:
    """Hold ``directory``'s lock for the block, or raise a FlowDPTError naming the process that holds it."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    path = d / LOCK_FILE
    refuse_symlink(path)
    key = str(path.resolve())
    if key in _held:
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    while True:
        fd = _open_lock(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.pread(fd, 4096, 0) or b"{}")
            except (OSError, ValueError):
                holder = {}
            holder = holder if isinstance(holder, dict) else {}
            os.close(fd)
            who = (f"{holder.get('what', 'flowdpt')} (pid {holder.get('pid', '?')} on {holder.get('host', '?')}, "
                   f"since {holder.get('since', '?')})")
            raise FlowDPTError(f"{d} is in use by {who}; wait for it to finish or stop it, then rerun "
                               f"(a process that dies releases the lock by itself)") from None
        try:  # the file may have been removed by a holder releasing it between our open and our flock
            if os.lstat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, json.dumps({"what": what, "pid": os.getpid(), "host": socket.gethostname(),
                             "since": time.strftime("%Y-%m-%d %H:%M:%S")}).encode())
    _held[key] = 1
    try:
        yield
    finally:
        del _held[key]
        path.unlink(missing_ok=True)  # while still held, so no one can take a file that is going away
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

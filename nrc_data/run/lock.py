"""One run at a time on an output directory.

Every command that writes a directory (collect, ingest, merge, shard, train) holds an
exclusive ``flock`` on ``OUT/.nrc.lock`` while it runs. A second run on the same directory is
refused at once with one line naming the directory and the run holding it. The kernel drops
the lock when its process ends, however it ends (SIGKILL included), so a killed run never
leaves a stale lock behind: the same command resumes at once (processes it forked, such as
DataLoader workers, close their copy of the descriptor, so they do not hold it).

The file holds a line describing the holder (command, pid, host, start time) while the lock
is held, and is emptied when the run ends, so a finished directory's bytes do not depend on
who wrote it or when.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path

from .errors import DatasetError
from .fileio import loads_json, make_folder, naming

LOCK_NAME = ".nrc.lock"

# The descriptors of the flocks this process holds (an output directory's, the shard cache's).
# A forked child (a DataLoader worker) shares each one's open file, and with it the flock: a
# killed run's workers would hold its directory until they notice and exit (seconds), refusing
# an immediate resume, and keep a cached shard held after its reader let it go. The child
# closes them.
HELD_LOCKS: set[int] = set()


def _close_held_in_child() -> None:
    for fd in HELD_LOCKS:
        os.close(fd)
    HELD_LOCKS.clear()


os.register_at_fork(after_in_child=_close_held_in_child)


class DirectoryBusy(DatasetError):
    """Another run holds the output directory."""


@contextlib.contextmanager
def output_lock(root: Path, command: str):
    """Hold ``root``'s lock for the duration of the block (``root`` is created if need be);
    DirectoryBusy naming ``root`` and its holder if another run holds it."""
    root = Path(root)
    make_folder(root)
    fd = os.open(root / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    owner = os.getpid()  # a forked child unwinding this block must not touch fd: it closed its copy
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DirectoryBusy(f"{root}: in use by another run ({_holder(fd)}); wait for it to end, "
                                "or use another `out`") from None
        holder = {"command": command, "pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        with naming(root / LOCK_NAME):  # a full disk: the first write of a run
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
        HELD_LOCKS.add(fd)
        try:
            yield
        finally:
            if os.getpid() == owner:
                HELD_LOCKS.discard(fd)
                os.ftruncate(fd, 0)
    finally:
        if os.getpid() == owner:
            os.close(fd)  # closing the descriptor releases the lock


def _holder(fd: int) -> str:
    try:
        h = loads_json(os.pread(fd, 4096, 0) or b"{}")
        return f"{h['command']}, pid {h['pid']} on {h['host']}, since {h['started']}"
    except (ValueError, KeyError, TypeError):
        return "holder unknown"

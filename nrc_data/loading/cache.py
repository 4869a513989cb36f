"""The local cache of remote shards: whole shards in one directory, shared by the readers
(DataLoader workers and ranks) of a machine, under a limit in bytes.

``CACHE/<name>.tar`` is a shard, named by the sha256 its manifest lists (so a cached copy is
that content, whatever URL it came from), or by the sha256 of its URL where no manifest lists
it; ``CACHE/<name>.lock`` is its lock, ``CACHE/.<name>.tar.tmp`` its download in progress,
``CACHE/.lock`` the cache's own lock. All locks are ``flock``s, which the kernel drops with
their process however it ends (kill -9 too): nothing a killed run leaves blocks the next.

- **Fetching**: under the shard's exclusive lock (one reader of the machine fetches it, the
  others wait for it), into the temporary file, made the shard's size at once (the room it
  takes counts from the start), checked (size, sha256: a mismatch is one line and the copy
  is deleted), then renamed: a partial download is never read.
- **Holding**: a reader holds a shard's lock shared while it may read it; taking it touches
  the file, whose mtime is its last use.
- **Room**: before a fetch, under the cache's lock (which a download's rename takes too, so
  that every shard and download is counted), the least recently used shards no reader
  holds are deleted until the new one fits the limit; a stale temporary (its fetcher gone:
  its lock is free) is deleted too. Where the shards readers hold leave no room, the fetch
  goes on past the limit and says so once: readers waiting for room would wait on each other.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shutil
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import make_folder, temp_path, write_bytes_atomic
from nrc_data.run.lock import HELD_LOCKS  # closed in a forked child: a worker keeps no shard held

from .remote import Cancelled, RemoteShard, download, read_remote, remote_size

POLL_S = 0.02  # a reader waiting for a shard another fetches checks this often whether it closed

def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/nrc/shards``, ``~/.cache/nrc/shards`` without it."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "nrc" / "shards"


@dataclass(frozen=True)
class RemoteShards:
    """What a reader needs to read remote shards: each shard by URL, the cache's directory and
    its limit in bytes (None: none)."""

    shards: dict[str, RemoteShard]
    cache_dir: Path
    cache_limit: int | None = None


def cache_name(shard: RemoteShard) -> str:
    """What a shard's files in the cache are named by: its manifest's sha256, or its URL's."""
    return shard.sha256 or hashlib.sha256(shard.url.encode()).hexdigest()


class Held:
    """A shard held in the cache: ``path`` is its file, kept until ``release()``."""

    def __init__(self, path: Path, fd: int):
        self.path, self.fd = path, fd

    def release(self) -> None:
        if self.fd >= 0:
            HELD_LOCKS.discard(self.fd)
            os.close(self.fd)  # closing the descriptor drops the lock
            self.fd = -1


class ShardCache:
    """The cache at ``root`` (made if need be; stale temporaries swept), holding at most
    ``limit`` bytes of shards (None: no limit)."""

    def __init__(self, root: Path, limit: int | None = None):
        self.root, self.limit = Path(root), limit
        make_folder(self.root)
        self.said_over = False
        with self._cache_lock():
            self._scan(keep=None)

    def hold(self, shard: RemoteShard, stop: threading.Event | None = None) -> Held:
        """``shard`` in the cache, fetched if it is not, held until released. DatasetError in one
        line for a fetch that fails (see remote.download); Cancelled once ``stop`` is set while
        it waits for another's fetch of it (its own fetch, once begun, goes on: the shard is
        the next reader's, as every reader of a machine reads the same order)."""
        name = cache_name(shard)
        path = self.root / f"{name}.tar"
        fd = os.open(self.root / f"{name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            while True:
                _lock(fd, fcntl.LOCK_SH, stop)
                if path.is_file():
                    now = time.time_ns()  # its last use (given: the clock the kernel stamps files by is coarse)
                    os.utime(path, ns=(now, now))
                    HELD_LOCKS.add(fd)
                    return Held(path, fd)
                fcntl.flock(fd, fcntl.LOCK_UN)
                _lock(fd, fcntl.LOCK_EX, stop)
                if not path.is_file():  # nobody fetched it meanwhile
                    self._fetch(shard, name, path)
                # Then shared again: flock's conversion is no atomic one (an eviction may come
                # between), so the loop checks the file is still there.
                fcntl.flock(fd, fcntl.LOCK_UN)
        except BaseException:
            os.close(fd)
            raise

    def _fetch(self, shard: RemoteShard, name: str, path: Path) -> None:
        size = shard.bytes if shard.bytes is not None else remote_size(shard.url)
        tmp = temp_path(path)
        with self._cache_lock():
            self._make_room(size, keep=tmp.name)
            with open(tmp, "wb") as f:
                f.truncate(size)
        try:
            with open(tmp, "r+b") as f:
                try:
                    download(shard.url, f, size, shard.sha256)
                except FileNotFoundError:
                    raise DatasetError(f"{shard.url}: not found" + (" (its manifest lists it)" if shard.sha256 else "")) \
                        from None
            with self._cache_lock():  # renamed between a listing and its stat, it would count for neither name
                os.replace(tmp, path)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def _make_room(self, size: int, keep: str) -> None:
        """Delete least recently used shards no reader holds until ``size`` more bytes fit the
        limit (under the cache's lock); past the limit, said once, where they do not."""
        if self.limit is None:
            return
        shards, used = self._scan(keep)
        for _, nbytes, name in sorted(shards):
            if used + size <= self.limit:
                break
            if _delete_unheld(self.root, name, ".tar"):
                used -= nbytes
        if used + size > self.limit and not self.said_over:
            warnings.warn(f"{self.root}: the shard cache goes past its limit of {self.limit} bytes ({used + size} "
                          "with the shard being fetched): readers hold more shards at once than it holds; a larger "
                          "cache_limit keeps it within", stacklevel=2)
            # Once said: raised as an error (in a fetch thread, maybe one nobody reads), the next fetch past says it.
            self.said_over = True

    def _scan(self, keep: str | None) -> tuple[list[tuple[float, int, str]], int]:
        """(last use in ns, bytes, name) of each cached shard and the bytes the cache holds (downloads in
        progress at their full size); stale temporaries, other than ``keep``, deleted."""
        shards, used = [], 0
        for entry in os.scandir(self.root):
            if entry.name.endswith(".tar.tmp") and entry.name != keep:
                if _delete_unheld(self.root, entry.name[1:-len(".tar.tmp")], ".tar.tmp", prefix="."):
                    continue
            elif not entry.name.endswith(".tar"):
                continue
            with contextlib.suppress(FileNotFoundError):
                stat = entry.stat()
                used += stat.st_size
                if entry.name.endswith(".tar") and not entry.name.startswith("."):
                    shards.append((stat.st_mtime_ns, stat.st_size, entry.name[:-len(".tar")]))
        return shards, used

    def used(self) -> int:
        """Bytes of shards and downloads the cache holds now."""
        with self._cache_lock():
            return self._scan(keep="")[1]

    @contextlib.contextmanager
    def _cache_lock(self):
        fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # held for a directory listing at most
            yield
        finally:
            os.close(fd)


def _lock(fd: int, kind: int, stop: threading.Event | None) -> None:
    """``flock(fd, kind)``, waiting as long as another holds it; Cancelled once ``stop`` is set."""
    while True:
        try:
            fcntl.flock(fd, kind | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if stop is not None and stop.is_set():
                raise Cancelled() from None
            time.sleep(POLL_S)


def _delete_unheld(root: Path, name: str, suffix: str, prefix: str = "") -> bool:
    """Delete ``root/<prefix><name><suffix>`` unless its shard's lock is held (by a reader, or
    its fetcher); whether it was deleted."""
    fd = os.open(root / f"{name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return False
    try:
        (root / f"{prefix}{name}{suffix}").unlink(missing_ok=True)
        return True
    finally:
        os.close(fd)


def cached_index(cache_dir: Path, url: str, sha256: str) -> tuple[bytes, str]:
    """The bytes of a pair dataset's index at ``url`` (its manifest's ``sha256``) and their
    sha256: the cache's copy, ``CACHE/index-<sha256>.parquet``, or fetched and kept there, once
    per machine (under its lock: the other readers and ranks wait for it, then read the copy;
    written atomically). A copy that is not that content is fetched again; fetched bytes that
    are not it are returned unkept, for the caller's check to name. Outside the shard limit:
    one index a dataset, about a hundredth of its shards' bytes."""
    make_folder(cache_dir)
    path = Path(cache_dir) / f"index-{sha256}.parquet"
    fd = os.open(Path(cache_dir) / f"index-{sha256}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        if path.is_file() and (digest := hashlib.sha256(data := path.read_bytes()).hexdigest()) == sha256:
            return data, digest
        data = read_remote(url)
        digest = hashlib.sha256(data).hexdigest()
        if digest == sha256:
            write_bytes_atomic(path, data)
        return data, digest
    finally:
        os.close(fd)  # closing the descriptor drops the lock


def check_cache(remote: RemoteShards, held_at_once: int) -> None:
    """DatasetError in one line, before anything is fetched, for a cache that cannot work: a
    limit below what a reader holds at once (the ``held_at_once`` largest shards), or, without
    a limit, a dataset larger than the free space of the cache's disk."""
    sizes = sorted((s.bytes for s in remote.shards.values() if s.bytes is not None), reverse=True)
    if remote.cache_limit is not None:
        least = sum(sizes[:held_at_once])
        if remote.cache_limit < least:
            raise DatasetError(f"{remote.cache_dir}: `cache_limit` {remote.cache_limit} bytes is less than what a reader "
                               f"holds at once, the {min(held_at_once, len(sizes))} largest shards ({least} bytes): "
                               f"give at least {least}")
        return
    make_folder(remote.cache_dir)
    free = shutil.disk_usage(remote.cache_dir).free
    missing = sum(s.bytes for s in remote.shards.values()
                  if s.bytes is not None and not (remote.cache_dir / f"{cache_name(s)}.tar").is_file())
    if missing > free:
        raise DatasetError(f"{remote.cache_dir}: the shards not cached yet are {missing} bytes, more than the {free} "
                           "bytes free there: give a `cache_limit` (least recently used shards are then evicted)")

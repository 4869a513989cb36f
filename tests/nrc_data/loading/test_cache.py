"""The shard cache (loading/cache.py): atomic, checked, least recently used by bytes within its
limit, a held shard never evicted, shared by processes, nothing left by kill -9 that blocks."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings

import pytest
from conftest import ROOT, wait_until
from servers import quick_retries, served  # noqa: F401: fixtures

from nrc_data.loading.cache import RemoteShards, ShardCache, cache_name, check_cache
from nrc_data.loading.remote import RemoteShard
from nrc_data.run.errors import DatasetError


def listed_shards(server, split="train") -> list[RemoteShard]:
    """The served dataset's shards of ``split`` as its manifest lists them."""
    manifest = json.loads((server.root / "manifest.json").read_text())
    return [RemoteShard(f"{server.url}/{e['path']}", e["sha256"], e["bytes"]) for e in manifest["shards"]
            if e["path"].startswith(f"{split}/")]


def cached(root) -> dict[str, int]:
    """The files of the cache's shards and downloads, by name, with their sizes."""
    return {p.name: p.stat().st_size for p in root.iterdir() if p.name.endswith((".tar", ".tmp"))}


def test_a_shard_is_fetched_once_checked_and_then_read_from_its_file(served, tmp_path):
    shard = listed_shards(served)[0]
    cache = ShardCache(tmp_path / "cache")
    held = cache.hold(shard)
    assert held.path.read_bytes() == (served.root / "train/pairs-000000.tar").read_bytes()
    assert held.path.name == f"{shard.sha256}.tar"  # named by its content: any URL of it finds it
    held.release()
    again = ShardCache(tmp_path / "cache").hold(shard)
    again.release()
    assert served.gets["train/pairs-000000.tar"] == 1


def test_a_changed_shard_is_one_line_and_its_copy_is_discarded(served, tmp_path):
    shard = listed_shards(served)[0]
    path = served.root / "train/pairs-000000.tar"
    data = bytearray(path.read_bytes())
    data[1000] ^= 0xFF  # the same size, other bytes
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError) as e:
        ShardCache(tmp_path / "cache").hold(shard)
    assert str(e.value) == (f"{shard.url}: its sha256 differs from its manifest's: the shard changed on the server "
                            "since its manifest was written (the download was discarded)")
    assert cached(tmp_path / "cache") == {}


def test_the_least_recently_used_unheld_shard_goes_first_and_a_held_one_never(served, tmp_path):
    a, b, c = listed_shards(served)
    cache = ShardCache(tmp_path / "cache", limit=a.bytes + b.bytes + c.bytes - 1)  # two of them fit
    for shard in (a, b, a):  # a used last
        cache.hold(shard).release()
    held_c = cache.hold(c)
    assert set(cached(tmp_path / "cache")) == {f"{a.sha256}.tar", f"{c.sha256}.tar"}  # b went
    held_a = cache.hold(a)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        held_b = cache.hold(b)  # a and c held: no room, and no wait either (it would never end)
        held_b.release()
        cache.hold(b).release()
    assert set(cached(tmp_path / "cache")) == {f"{a.sha256}.tar", f"{b.sha256}.tar", f"{c.sha256}.tar"}
    assert [str(w.message) for w in said] == [
        f"{tmp_path / 'cache'}: the shard cache goes past its limit of {cache.limit} bytes "
        f"({a.bytes + b.bytes + c.bytes} with the shard being fetched): readers hold more shards at once than it "
        "holds; a larger cache_limit keeps it within"]  # once
    held_a.release()
    held_c.release()
    d = listed_shards(served, "val")[2]  # the smallest
    cache.hold(d).release()  # the next fetch takes it back within its limit: c, used least recently, goes
    assert set(cached(tmp_path / "cache")) == {f"{a.sha256}.tar", f"{b.sha256}.tar", f"{d.sha256}.tar"}
    assert sum(cached(tmp_path / "cache").values()) <= cache.limit



def test_a_download_renamed_while_another_fetch_makes_room_still_counts_against_the_limit(served, tmp_path,
                                                                                         monkeypatch):
    from nrc_data.loading import cache as cache_module

    a, b, c = listed_shards(served)
    root = tmp_path / "cache"
    cache = ShardCache(root, limit=a.bytes + b.bytes + c.bytes - 1)  # two of them fit
    cache.hold(c).release()
    downloaded, go = threading.Event(), threading.Event()
    real_download, real_scandir = cache_module.download, os.scandir

    def download_then_wait(*args, **kwargs):  # a's download done, its rename not yet
        real_download(*args, **kwargs)
        downloaded.set()
        go.wait(10)

    def listing_then_rename(path):  # b's fetch lists a's download, then a's fetch renames it (if it can)
        entries = list(real_scandir(path))
        if any(e.name.endswith(".tar.tmp") for e in entries) and not go.is_set():
            go.set()
            deadline = time.time() + 0.5
            while not (root / f"{a.sha256}.tar").exists() and time.time() < deadline:
                time.sleep(0.01)
        return entries

    monkeypatch.setattr(cache_module, "download", download_then_wait)
    monkeypatch.setattr(cache_module.os, "scandir", listing_then_rename)
    fetch_a = threading.Thread(target=lambda: cache.hold(a).release())
    fetch_a.start()
    assert downloaded.wait(10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # past its limit would be said
        cache.hold(b).release()
    fetch_a.join(10)
    assert go.is_set() and not fetch_a.is_alive()
    assert set(cached(root)) == {f"{a.sha256}.tar", f"{b.sha256}.tar"}, \
        f"a download renamed while b's fetch made room counted for nothing: {cached(root)} past {cache.limit}"



def test_past_its_limit_raised_as_an_error_is_raised_again_by_the_next_fetch_past_it(served, tmp_path):
    a, b, c = listed_shards(served)
    cache = ShardCache(tmp_path / "cache", limit=a.bytes + b.bytes + c.bytes - 1)  # two of them fit
    held = [cache.hold(a), cache.hold(c)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # in a fetch thread, the first may end in a fetch nobody reads
        for _ in range(2):
            with pytest.raises(UserWarning, match="the shard cache goes past its limit"):
                cache.hold(b)
    for h in held:
        h.release()
    assert set(cached(tmp_path / "cache")) == {f"{a.sha256}.tar", f"{c.sha256}.tar"}


_FETCH = """
import sys
from nrc_data.loading.cache import ShardCache
from nrc_data.loading.remote import RemoteShard
url, sha256, size = sys.argv[2:5]
ShardCache(sys.argv[1]).hold(RemoteShard(url, sha256, int(size)))
"""


def test_a_fetch_killed_mid_download_leaves_nothing_read_and_nothing_that_blocks(served, tmp_path):
    shard = listed_shards(served)[0]
    root = tmp_path / "cache"
    served.stall["train/pairs-000000.tar"] = 5000  # the download stops after 5000 bytes
    fetcher = subprocess.Popen([sys.executable, "-c", _FETCH, str(root), shard.url, shard.sha256, str(shard.bytes)],
                               cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        wait_until(lambda: root.is_dir() and any(name.endswith(".tmp") for name in cached(root)), 60)
        assert f"{shard.sha256}.tar" not in cached(root)  # a partial download is never under the shard's name
    finally:
        os.kill(fetcher.pid, signal.SIGKILL)
        fetcher.wait(timeout=10)
    del served.stall["train/pairs-000000.tar"]
    cache = ShardCache(root)  # its fetcher's lock went with it: its temporary is swept at once
    assert cached(root) == {}
    cache.hold(shard).release()
    assert (root / f"{shard.sha256}.tar").read_bytes() == (served.root / "train/pairs-000000.tar").read_bytes()


_HOLD = _FETCH + """
print("held", flush=True)
sys.stdin.read()  # held until killed
"""


def test_a_reader_killed_while_it_holds_a_shard_leaves_the_shard_evictable(served, tmp_path):
    a, b, _ = listed_shards(served)
    root = tmp_path / "cache"
    reader = subprocess.Popen([sys.executable, "-c", _HOLD, str(root), a.url, a.sha256, str(a.bytes)], cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": str(ROOT)}, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert reader.stdout.readline() == b"held\n"
        cache = ShardCache(root, limit=a.bytes + b.bytes - 1)  # one of them fits
        assert cached(root) == {f"{a.sha256}.tar": a.bytes}
    finally:
        os.kill(reader.pid, signal.SIGKILL)
        reader.wait(timeout=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a held a would take the cache past its limit, said so
        cache.hold(b).release()
    assert cached(root) == {f"{b.sha256}.tar": b.bytes}  # a, its holder gone, made room


def test_a_limit_below_what_a_reader_holds_is_refused_before_any_fetch(served, tmp_path):
    shards = listed_shards(served)
    remote = RemoteShards({s.url: s for s in shards}, tmp_path / "cache", cache_limit=1000)
    largest = sorted((s.bytes for s in shards), reverse=True)
    with pytest.raises(DatasetError, match=f"`cache_limit` 1000 bytes is less than what a reader holds at once, the 2 "
                                           f"largest shards \\({largest[0] + largest[1]} bytes\\): give at least"):
        check_cache(remote, held_at_once=2)
    check_cache(RemoteShards(remote.shards, remote.cache_dir, largest[0] + largest[1]), held_at_once=2)
    assert served.gets == {}


def test_without_a_limit_a_dataset_larger_than_the_free_disk_is_refused(served, tmp_path, monkeypatch):
    from nrc_data.loading import cache as cache_module

    shards = listed_shards(served)
    ShardCache(tmp_path / "cache").hold(shards[0]).release()
    remote = RemoteShards({s.url: s for s in shards}, tmp_path / "cache")
    missing = shards[1].bytes + shards[2].bytes  # the cached one needs no room

    class Usage:
        free = missing - 1

    monkeypatch.setattr(cache_module.shutil, "disk_usage", lambda path: Usage)
    with pytest.raises(DatasetError, match=f"the shards not cached yet are {missing} bytes, more than the "
                                           f"{missing - 1} bytes free there: give a `cache_limit`"):
        check_cache(remote, held_at_once=2)
    Usage.free = missing
    check_cache(remote, held_at_once=2)
    assert cache_name(shards[0]) == shards[0].sha256 and len(cache_name(RemoteShard("http://x/y.tar"))) == 64

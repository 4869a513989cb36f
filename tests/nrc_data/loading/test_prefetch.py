"""A reader's shards fetched ahead (loading/prefetch.py): the next reads' shards held while the
reader works, never more than the window at once, each let go after its last read."""

import threading
import time
from pathlib import Path

from conftest import wait_until

from nrc_data.loading.prefetch import Prefetch
from nrc_data.loading.remote import Cancelled, RemoteShard


class CountingCache:
    """Holds any shard at once (its path named by its URL), counting what is held."""

    def __init__(self):
        self.held, self.most, self.lock = set(), 0, threading.Lock()

    def hold(self, shard, stop):
        cache = self

        class Held:
            path = Path(shard.url)

            def release(self):
                with cache.lock:
                    cache.held.discard(shard)

        with self.lock:
            self.held.add(shard)
            self.most = max(self.most, len(self.held))
        return Held()


def test_shards_are_held_ahead_within_the_window_and_let_go_after_their_last_read():
    a, b, c, d = (RemoteShard(name) for name in "abcd")
    steps = [[a], [a, b], [c], [c, d], [d]]
    cache, released = CountingCache(), []
    prefetch = Prefetch(cache, steps, window=2, on_release=released.append)
    seen = []
    for paths in prefetch:
        seen.append(sorted(str(p) for p in paths.values()))
        assert set(prefetch.held) <= {a, b, c, d} and len(prefetch.held) <= 2
    prefetch.close()
    assert seen == [["a"], ["a", "b"], ["c"], ["c", "d"], ["d"]]
    assert released == [a, b, c, d] and cache.most <= 2 and cache.held == set()


def test_a_read_needing_more_shards_than_the_window_gets_them_all():
    shards = [RemoteShard(str(i)) for i in range(5)]
    prefetch = Prefetch(CountingCache(), [shards, shards[:1]], window=2)
    assert [len(paths) for paths in prefetch] == [5, 1]


class StallingCache:
    """Every fetch waits until the reader closes."""

    def hold(self, shard, stop):
        stop.wait()
        raise Cancelled()


def test_closing_ends_waits_for_shards_at_once():
    prefetch = Prefetch(StallingCache(), [[RemoteShard("a")], [RemoteShard("b")]], window=2)
    reading = iter(prefetch)
    threading.Timer(0.2, prefetch.close).start()
    start = time.monotonic()
    try:
        next(reading)
    except Cancelled:
        pass
    assert time.monotonic() - start < 2
    wait_until(lambda: not any(t.is_alive() for t in prefetch.threads), 2)

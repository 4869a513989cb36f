"""A reader's remote shards fetched ahead of need: the shards of its coming reads taken into the
cache by a few threads while it decodes, so that decoding does not wait on the network.

The reader says, in order, which shards each of its reads (a batch, a shard read whole) needs;
``Prefetch`` holds the shards of the reads ahead, as many reads ahead as keep at most
``window`` shards held at once (the next read's always, however many it needs), and lets each
go after the last read of those ahead that needs it.
"""

from __future__ import annotations

import itertools
import queue
import threading
from collections import deque
from concurrent.futures import Future
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

from .cache import Held, ShardCache
from .remote import RemoteShard

FETCH_THREADS = 2  # fetches a reader has in flight at once
_END = object()


class Prefetch:
    """Held paths of the shards of each of ``steps`` in turn (see the module's docstring);
    ``on_release(shard)`` hears of each shard let go; ``close()`` lets go of every shard and
    drops the fetches not begun (one in flight ends in the background, its shard let go)."""

    def __init__(self, cache: ShardCache, steps: Iterable[Sequence[RemoteShard]], window: int,
                 on_release: Callable[[RemoteShard], None] | None = None, threads: int = FETCH_THREADS):
        self.cache, self.steps, self.window, self.on_release = cache, iter(steps), window, on_release
        self.held: dict[RemoteShard, Future] = {}
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.closed = False
        self.todo: queue.SimpleQueue = queue.SimpleQueue()
        self.threads = [threading.Thread(target=self._fetch, daemon=True) for _ in range(threads)]
        for thread in self.threads:
            thread.start()

    def __iter__(self) -> Iterator[dict[RemoteShard, Path]]:
        ahead: deque[list[RemoteShard]] = deque()  # the steps read ahead, the next one first
        waiting = _END  # a step read from ``steps`` that did not fit the window yet
        while True:
            while True:
                step = next(self.steps, _END) if waiting is _END else waiting
                waiting = _END
                if step is _END:
                    break
                new = [shard for shard in dict.fromkeys(step) if shard not in self.held]
                if ahead and len(self.held) + len(new) > self.window:
                    waiting = step
                    break
                for shard in new:
                    self.held[shard] = self._submit(shard)
                ahead.append(list(step))
            if not ahead:
                return
            step = ahead.popleft()
            yield {shard: self.held[shard].result().path for shard in step}
            needed = set(itertools.chain.from_iterable(ahead))
            for shard in [s for s in self.held if s not in needed]:
                self.held.pop(shard).result().release()
                if self.on_release is not None:
                    self.on_release(shard)

    def _submit(self, shard: RemoteShard) -> Future:
        future: Future = Future()
        self.todo.put((shard, future))
        return future

    def _fetch(self) -> None:
        while (item := self.todo.get()) is not None:
            shard, future = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                held = self.cache.hold(shard, self.stop)
            except BaseException as e:  # noqa: BLE001: the reader raises it when it needs the shard
                future.set_exception(e)
                continue
            with self.lock:
                if not self.closed:
                    future.set_result(held)
                    continue
            held.release()  # fetched after the reader closed: nobody will let it go

    def close(self) -> None:
        self.stop.set()
        for _ in self.threads:
            self.todo.put(None)
        for future in self.held.values():
            future.cancel()
        with self.lock:
            self.closed = True
            done: list[Held] = [f.result() for f in self.held.values()
                                if f.done() and not f.cancelled() and f.exception() is None]
        for held in done:
            held.release()
        self.held.clear()

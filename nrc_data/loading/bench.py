"""Loader throughput on a pair dataset: the loader itself, and the decode limit it is held to
(decoding the same encoded images in a tight loop in one process). Used by
``nrc-data bench-loader`` and ``benchmarks/loader.py``."""

from __future__ import annotations

import itertools
import time
from typing import Callable, Iterator

import numpy as np

from nrc_data.contract.fields import PAIR_FIELDS

from .dataset import PREFETCH_FACTOR, make_loader
from .stream import LoaderConfig
from .decode import decode_into_slabs, decode_pair
from .shards import resolve_shards
from .slabs import SlabRing, convert_slab
from .stages import read_samples


def loader_pairs_per_s(shards, workers: int, batches: int, batch_size: int = 16, rays: int | None = None,
                       compact: bool = False, on_batch: Callable[[], None] | None = None,
                       sampling: str = "exact", shuffle_block: int | None = None, cache_dir=None) -> float:
    """Pairs per second over ``batches`` batches, after one warm-up batch (worker start-up);
    exact epochs shorter than that follow one another, the workers kept (no restart)."""
    urls, _ = resolve_shards(shards)
    epoch_pairs = (batches + 1) * batch_size if sampling == "resample" else None
    loader = make_loader(urls, batch_size=batch_size, num_workers=workers, rays=rays, compact=compact,
                         sampling=sampling, epoch_pairs=epoch_pairs, persistent_workers=workers > 0,
                         shuffle_block=shuffle_block, cache_dir=cache_dir)
    it = itertools.islice(_epoch_after_epoch(loader), batches + 1)
    next(it)
    start = time.perf_counter()
    n = 0
    for batch in it:
        n += len(batch["__key__"])
        if on_batch:
            on_batch()
    seconds = time.perf_counter() - start
    loader.close()
    return n / seconds


def epoch_coverage(shards, sampling: str, batch_size: int = 16, epochs: int = 3) -> list[float]:
    """Per epoch, the share of an epoch's pairs that are distinct (1.0: every pair once)."""
    urls, _ = resolve_shards(shards)
    loader = make_loader(urls, batch_size=batch_size, num_workers=1, maps=(), sampling=sampling,
                         persistent_workers=True)
    shares = []
    for epoch in range(epochs):
        loader.set_epoch(epoch)
        keys = [k for batch in loader for k in batch["__key__"]]
        shares.append(round(len(set(keys)) / len(keys), 3))
    loader.close()
    return shares


def _epoch_after_epoch(loader) -> Iterator[dict]:
    for epoch in itertools.count():
        loader.set_epoch(epoch)
        yield from loader


def decode_limit_pairs_per_s(shards, pairs: int, batch_size: int | None = None) -> float:
    """Pairs per second decoding the images of ``pairs`` pairs (held in memory) in one loop,
    into fresh arrays; or with ``batch_size``, into the rows of a ring of batch buffers as many
    as a worker's slabs: the memory writes that any loader's batches cost on top."""
    urls, _ = resolve_shards(shards)
    samples = []
    stream = read_samples(urls * (pairs // 10 + 1))
    while len(samples) < pairs:
        samples.append(next(stream))
    names = [(name, field.codec.decode, (f"{name}.jpg", f"{name}.png"))  # what the loader decodes by default
             for name, field in PAIR_FIELDS.items() if not field.opt_in]
    ring = []
    if batch_size:
        first = decode_pair(samples[0])
        ring = [{name: np.empty((batch_size, *first[name].shape), first[name].dtype) for name, _, _ in names}
                for _ in range(PREFETCH_FACTOR + 1)]
    start = time.perf_counter()
    for i, sample in enumerate(samples):
        row = {name: a[i % batch_size] for name, a in ring[i // batch_size % len(ring)].items()} if ring else {}
        for name, decode, keys in names:
            for key in keys:
                if key in sample:
                    decode(sample[key], row.get(name))
    return len(samples) / (time.perf_counter() - start)


def convert_pairs_per_s(shards, batch_size: int, compact: bool, repeats: int = 20) -> float:
    """Pairs per second the main process converts out of a worker's slab into batch tensors:
    its ceiling, whatever the number of workers."""
    urls, _ = resolve_shards(shards)
    cfg = LoaderConfig(batch_size=batch_size, epoch_pairs=batch_size)
    ring = SlabRing(1)
    rng = np.random.default_rng(0)
    slot = next(decode_into_slabs(read_samples(urls * batch_size), cfg, ring, [0], lambda sample: rng))["__slot__"]
    batch = None
    start = time.perf_counter()
    for _ in range(repeats):  # as in a training loop, the last batch is held while the next comes
        batch = convert_slab(ring.arrays[slot], compact)
    seconds = time.perf_counter() - start
    del batch
    return repeats * batch_size / seconds


def epochs_seconds(shards, workers: int, epochs: int, epoch_batches: int, batch_size: int, persistent: bool) -> float:
    """Seconds to load ``epochs`` epochs of ``epoch_batches`` batches, as a training loop does
    (``set_epoch`` before each), with workers started anew every epoch or kept (``persistent``):
    the first epoch's start-up included, which both pay."""
    urls, _ = resolve_shards(shards)
    loader = make_loader(urls, batch_size=batch_size, num_workers=workers, epoch_pairs=epoch_batches * batch_size,
                         persistent_workers=persistent, sampling="resample")
    start = time.perf_counter()
    for epoch in range(epochs):
        loader.set_epoch(epoch)
        for _ in loader:
            pass
    return time.perf_counter() - start


def bench_epochs(shards, workers: int, epochs: int, epoch_batches: int, batch_size: int, rounds: int) -> dict:
    """What restarting the workers every epoch costs and what persistent workers save: the
    best of ``rounds`` interleaved runs of each, their ratio, and the cost of one restart."""
    if epochs < 2 or min(workers, epoch_batches, rounds) < 1:
        raise ValueError(f"need epochs >= 2 and workers, epoch_batches, rounds >= 1, got {epochs}, {workers}, "
                         f"{epoch_batches}, {rounds}")
    best = {True: float("inf"), False: float("inf")}
    for _ in range(rounds):
        for persistent in best:
            best[persistent] = min(best[persistent], epochs_seconds(shards, workers, epochs, epoch_batches,
                                                                    batch_size, persistent))
    return {"workers": workers, "epochs": epochs, "epoch_batches": epoch_batches,
            "restarting_s": round(best[False], 3), "persistent_s": round(best[True], 3),
            "ratio_restarting_vs_persistent": round(best[False] / best[True], 3),
            "restart_cost_s": round((best[False] - best[True]) / (epochs - 1), 3)}


def loader_runs_per_round(workers: tuple[int, ...]) -> int:
    """Loader runs in each round of ``bench_loader`` (for a progress bar): one per worker
    count, one worker included, then one worker with compact batches."""
    return len(set(workers) | {1}) + 1


def bench_loader(shards, batches: int, batch_size: int, workers: tuple[int, ...], rounds: int,
                 on_batch: Callable[[], None] | None = None) -> dict:
    """The loader's figures on ``shards``: pairs/s per worker count, and for one worker the
    ratio to the decode limit, with the documented batch types and with ``compact`` ones.
    Each figure is the best of ``rounds`` runs, interleaved, so that a slow spell of a shared
    machine does not fall on one side of a ratio only."""
    if batches < 1 or rounds < 1:
        raise ValueError(f"batches and rounds must be at least 1, got {batches} and {rounds}")
    counts = sorted(set(workers) | {1})  # one worker always: the ratios are its
    runs = {f"w{w}": (lambda w=w: loader_pairs_per_s(shards, w, batches, batch_size, on_batch=on_batch)) for w in counts}
    runs["compact"] = lambda: loader_pairs_per_s(shards, 1, batches, batch_size, compact=True, on_batch=on_batch)
    runs["limit"] = lambda: decode_limit_pairs_per_s(shards, batches * batch_size)
    runs["into_batches"] = lambda: decode_limit_pairs_per_s(shards, batches * batch_size, batch_size)
    runs["convert"] = lambda: convert_pairs_per_s(shards, batch_size, compact=False)
    runs["convert_compact"] = lambda: convert_pairs_per_s(shards, batch_size, compact=True)
    best = {name: 0.0 for name in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            best[name] = max(best[name], run())
    return {
        "batch_size": batch_size,
        "rounds": rounds,
        "pairs_per_s": {str(w): round(best[f"w{w}"], 1) for w in workers},
        "pairs_per_s_1_worker_compact": round(best["compact"], 1),
        "decode_limit_pairs_per_s": round(best["limit"], 1),
        "ratio_vs_decode_limit": round(best["w1"] / best["limit"], 3),
        "decode_into_batches_pairs_per_s": round(best["into_batches"], 1),
        "ratio_vs_decode_into_batches": round(best["w1"] / best["into_batches"], 3),
        "ratio_vs_decode_limit_compact": round(best["compact"] / best["limit"], 3),
        "main_convert_pairs_per_s": round(best["convert"], 1),
        "main_convert_pairs_per_s_compact": round(best["convert_compact"], 1),
    }

"""The stream of one epoch's pair samples for this rank, split exactly between DataLoader
workers (PairStream), and the loader's settings (LoaderConfig).

Shuffled (training), ``sampling="exact"`` (the default): an epoch is a permutation of the
split's pairs that depends on (seed, epoch) alone (see order.py), every pair once, cut into
global batches of ``batch_size x world`` pairs, the last partial one dropped; rank r takes its
slice of each global batch, and worker w of W reads global batches w, w + W, ..., which the
DataLoader hands out round robin, so in order. The pairs a step sees depend on nothing but the
seed, the epoch, the batch's number and the global batch size: not on the workers, nor on the
world size, nor on a resume (``state_dict`` / ``load_state_dict``: the epoch and the global
batches consumed). Pairs are read by offset (``catalog.py``), one ``pread`` each; rays are
drawn from a generator keyed by (seed, epoch, pair). A corrupt pair is skipped and counted, and
its batch comes short.

Remote shards (s3://, gs://, http(s)://) are fetched whole into a local cache (cache.py) by
each reader ahead of its coming batches (prefetch.py) and read there as local shards: an exact
epoch from them takes the block-shuffled order, and so the batches of a local copy with the
same ``shuffle_block``.

``sampling="resample"``: shards drawn with replacement, for streams of unknown length. Every
reader (one DataLoader worker of one rank) draws shards at random from the whole list with its
own generator (seed, epoch, rank, worker) and yields an exact share of the rank's batches of
``epoch_pairs``: within an epoch a pair may come twice and another not at all, and the order
depends on the workers and ranks.

Workers may be persistent (kept from one epoch to the next: the same batches, without starting
processes, importing and opening shards anew each epoch): the epoch and the batch it starts at
reach them through shared memory, and each worker takes its slabs back as its epoch begins.

In order (evaluation): every pair exactly once. The pairs are numbered in order (shards in
order, samples in shard order; the counts per shard come from the manifest or the tar headers)
and cut into batches, the last one short; each rank takes a contiguous run of whole batches
(ranks differ by at most one batch), split contiguously between its workers, and each reader
reads only the shards its pairs lie in, skipping the samples outside its block.
"""

from __future__ import annotations

import itertools
import random
from dataclasses import dataclass
from typing import Iterable, Iterator

import numpy as np
import torch
import webdataset as wds

from nrc_data.contract.fields import DEFAULT_MAPS, PAIR_MAPS
from nrc_data.run.errors import ConfigError
from nrc_data.run.typed import check_ranges

from .cache import RemoteShards
from .catalog import PairCatalog, RemotePairs
from .decode import BatchEnd, decode_into_slabs
from .order import SAMPLINGS, PairGenerator, epoch_order, rank_slice
from .slabs import SlabRing, convert_slab
from .stages import NothingDecodes, read_block, read_samples, resampled_shards


def rank_and_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


@dataclass
class LoaderConfig:
    batch_size: int
    """pairs per batch (per rank); in [1, inf)"""
    epoch_pairs: int | None = None
    """pairs per epoch, all ranks together: with ``sampling="resample"``, the epoch's length;
    in order, the first ``epoch_pairs`` pairs, each once; None (and always for exact epochs):
    every pair; in [1, inf)"""
    shuffle: bool = True
    """shuffle (every rank the same number of full batches); False: every pair once, in order
    (ranks may differ by a batch, the last batch may be short)"""
    sampling: str = "exact"
    """how a shuffled epoch is drawn: exact (a permutation of the pairs, each once) or resample
    (shards drawn with replacement, for streams of unknown length)"""
    shuffle_block: int | None = None
    """exact epochs: None, a permutation of all pairs (remote shards, fetched whole: blocks of
    REMOTE_SHUFFLE_BLOCK); N, the shards permuted and the pairs of each N consecutive shards
    permuted among themselves (for shards read whole); in [1, inf)"""
    seed: int = 0
    shuffle_buffer: int = 1000
    """resample: encoded samples held for shuffling (128 px pairs: ~15 kB each)"""
    rays: int | None = None
    """target rays sampled per pair in the workers; None: none; in [1, inf)"""
    maps: tuple[str, ...] = DEFAULT_MAPS
    """per-pixel maps to decode when the shards hold them"""
    compact: bool = False
    """deliver images as uint8 and maps as uint16 (convert on the device with expand_compact)"""
    pin_memory: bool = False
    """deliver batches in page-locked memory (when CUDA is available), for fast copies to a GPU"""
    persistent_workers: bool = False
    """keep the DataLoader workers from one epoch to the next (the same batches; no restart)"""

    def __post_init__(self):
        check_ranges(self)  # the ranges the docstrings state; below, what a range cannot say
        if self.sampling not in SAMPLINGS:
            raise ConfigError("sampling", f"must be one of {', '.join(SAMPLINGS)}, got {self.sampling!r}")
        unknown = set(self.maps) - set(PAIR_MAPS)
        if unknown:
            raise ConfigError("maps", f": unknown maps {sorted(unknown)} (choose from {', '.join(PAIR_MAPS)})")

    @property
    def exact(self) -> bool:
        return self.shuffle and self.sampling == "exact"


def _share(n: int, i: int, parts: int) -> range:
    """Part ``i`` of ``parts`` of range(n): contiguous, sizes differing by at most one."""
    return range(n * i // parts, n * (i + 1) // parts)


class PairStream(torch.utils.data.IterableDataset):
    """Batches of one epoch for this rank, split exactly between the DataLoader's workers.

    ``counts``: the pairs of each shard, for reading in order (None: unknown, as for remote
    shards no manifest lists: each reader then reads from the first shard up to its block).
    ``catalog``: where every pair lies, for exact epochs (RemotePairs: through the cache).
    ``remote``: the remote shards and their cache."""

    def __init__(self, urls: list[str], cfg: LoaderConfig, counts: list[int] | None = None,
                 catalog: PairCatalog | RemotePairs | None = None, remote: RemoteShards | None = None):
        self.urls, self.cfg, self.counts, self.catalog, self.remote = list(urls), cfg, counts, catalog, remote
        # In shared memory: a worker kept from epoch to epoch (persistent) reads the ones set here.
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()
        self._start = torch.zeros((), dtype=torch.int64).share_memory_()  # the global batch an epoch starts at
        # Set in the main process before workers start: they do not see its process group.
        self.rank_world: tuple[int, int] | None = None
        # Per worker, a semaphore counting its free slabs (set by PairLoader).
        self.free_slabs: list | None = None
        self.slabs_per_worker = 1

    @property
    def epoch(self) -> int:
        return int(self._epoch)

    @epoch.setter
    def epoch(self, epoch: int) -> None:
        self._epoch.fill_(epoch)

    @property
    def start(self) -> int:
        return int(self._start)

    @start.setter
    def start(self, batch: int) -> None:
        self._start.fill_(batch)

    @property
    def pairs(self) -> int:
        """The pairs an epoch draws from: the split's (exact), or ``epoch_pairs``."""
        return len(self.catalog) if self.cfg.exact else self.cfg.epoch_pairs

    def epoch_batches(self, world: int) -> int:
        """Global batches in a shuffled epoch: the last partial one dropped."""
        return self.pairs // (world * self.cfg.batch_size)

    def rank_batches(self, rank: int, world: int) -> range:
        """The batches of rank ``rank`` this epoch: shuffled, global batch numbers, from the
        epoch's start (a count shared by all ranks); in order, the rank's contiguous run of the
        epoch's batches (the last one short if need be)."""
        cfg = self.cfg
        if cfg.exact:
            return range(self.start, self.epoch_batches(world))
        if cfg.shuffle:
            return range(max(1, self.epoch_batches(world)))
        return _share(-(-cfg.epoch_pairs // cfg.batch_size), rank, world)

    def exact_samples(self, epoch: int, batches: range, rank: int, world: int) -> Iterator[dict | BatchEnd]:
        """The encoded samples of this rank's slice of the global ``batches`` of ``epoch``,
        each batch followed by its BatchEnd."""
        order = epoch_order(self.cfg.seed, epoch, self.catalog.counts, self.cfg.shuffle_block)
        slices = [rank_slice(order, batch, rank, self.cfg.batch_size, world) for batch in batches]
        reader = self.catalog.reader()
        try:
            for batch, samples in zip(batches, reader.batches(slices)):
                yield from samples
                yield BatchEnd(batch, len(samples))
        finally:
            reader.close()

    def resampled_samples(self, rng: random.Random, pairs: int, watch: NothingDecodes) -> Iterator[dict]:
        """The encoded samples of a reader that will deliver ``pairs``: whole shards drawn
        with replacement, shuffled in a buffer."""
        stream = read_samples(resampled_shards(self.urls, rng), watch, self.remote)
        # No more buffered than this reader will deliver a few times over (short epochs).
        size = min(self.cfg.shuffle_buffer, 4 * pairs)
        return wds.shuffle(size, initial=size, rng=rng)(stream)

    def __iter__(self):
        cfg = self.cfg
        rank, world = self.rank_world or rank_and_world()
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        epoch = self.epoch
        watch = None  # exact and in order, the stream ends by itself
        if cfg.exact:  # worker w makes every W-th global batch: the DataLoader's round robin keeps them in order
            batches = self.rank_batches(rank, world)[worker::workers]
            stream = self.exact_samples(epoch, batches, rank, world)
            keyed = PairGenerator(cfg.seed, epoch)
            rays_rng = lambda sample: keyed(sample["__index__"])  # noqa: E731
        else:
            batches = _share(len(self.rank_batches(rank, world)), worker, workers)
            reader_rng = np.random.default_rng([cfg.seed, epoch, rank, worker])
            rays_rng = lambda sample: reader_rng  # noqa: E731
            if cfg.shuffle:
                watch = NothingDecodes(self.urls)
                stream = self.resampled_samples(random.Random(str([cfg.seed, epoch, rank, worker])),
                                                len(batches) * cfg.batch_size, watch)
            else:
                first = self.rank_batches(rank, world).start + batches.start
                stream = read_block(self.urls, self.counts, first * cfg.batch_size,
                                    min((first + len(batches)) * cfg.batch_size, cfg.epoch_pairs), self.remote)
        if not batches:
            return
        if info is None:  # one slab, converted before the next batch fills it
            yield from self._batches(stream, len(batches), SlabRing(1), rays_rng, None, watch)
            return
        if self.free_slabs is None:
            raise RuntimeError("a PairStream with DataLoader workers needs PairLoader (make_loader), which hands slabs back")
        free = self.free_slabs[worker]
        # A new epoch: the main process holds none of this worker's slabs (it converts a batch
        # before the next, and drops those of a left epoch), but may have released more than
        # it took to wake this worker as that epoch ended. Every slab is free again.
        while free.acquire(block=False):
            pass
        for _ in range(self.slabs_per_worker):
            free.release()
        ring = SlabRing(self.slabs_per_worker, shared=True, free=free)
        try:
            yield from self._batches(stream, len(batches), ring, rays_rng, worker, watch)
        except (ValueError, OSError) as e:  # bad data: passed on whole, raised as one line (PairLoader)
            yield {"__error__": (type(e), str(e))}

    def _batches(self, stream: Iterable[dict | BatchEnd], count: int, ring: SlabRing, rays_rng,
                 worker: int | None, watch: NothingDecodes | None) -> Iterator[dict]:
        """Up to ``count`` batches decoded from ``stream``, converted here (``worker`` None) or
        handed to the main process in their slabs; ``watch``: see NothingDecodes."""
        cfg = self.cfg
        pin = cfg.pin_memory and torch.cuda.is_available()
        skipped, reported = [0], 0
        # islice: a batch past this reader's share is never decoded (nor holds a slab).
        batches = decode_into_slabs(stream, cfg, ring, skipped, rays_rng, watch)
        for batch in itertools.islice(batches, count):
            slot = batch.pop("__slot__")
            if worker is None:
                batch.update(convert_slab(ring.arrays[slot], cfg.compact, pin, rows=len(batch["__key__"])))
            else:  # converted by the main process (SlabReader)
                batch.update(__worker__=worker, __slot__=slot, __slab__=ring.hand_over(slot))
            batch["__skipped__"] = skipped[0] - reported  # corrupt samples since the last batch
            reported = skipped[0]
            yield batch
        if skipped[0] > reported:  # in order, after the block's last batch (or all of it): a count alone
            yield {"__skipped__": skipped[0] - reported}

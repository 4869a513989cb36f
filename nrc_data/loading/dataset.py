"""The dataset and the loader: one epoch's batches for this rank, split between DataLoader
workers, converted out of shared slabs in the main process.

Shuffled (training): resampled shards with a fixed epoch length. Every reader (one DataLoader
worker of one rank, or the rank itself without workers) draws shards at random, with
replacement, from the whole list with its own generator (seed, epoch, rank, worker), and yields
an exact share of the rank's batches. So every rank gets data and all ranks yield the same
number of full batches whatever the number and sizes of the shards: no rank runs dry and hangs
a collective. The price: within one epoch a pair may come twice and another not at all.

Workers may be persistent (kept from one epoch to the next: the same batches, without starting
processes, importing and opening shards anew each epoch): the epoch reaches them through shared
memory, and each worker takes its slabs back as its epoch begins.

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
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch
import webdataset as wds

from nrc_data.contract.fields import PAIR_MAPS
from nrc_data.run.errors import DatasetError

from .decode import decode_into_slabs
from .shards import count_pairs, resolve_shards
from .slabs import SlabReader, SlabRing, convert_slab
from .stages import NothingDecodes, read_block, read_samples, resampled_shards


def rank_and_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


@dataclass
class LoaderConfig:
    batch_size: int
    """pairs per batch (per rank)"""
    epoch_pairs: int
    """pairs per epoch, all ranks together; in order: the first ``epoch_pairs`` pairs, each once"""
    shuffle: bool = True
    """resample shards and shuffle samples (every rank the same number of full batches); False:
    every pair once, in order (ranks may differ by a batch, the last batch may be short)"""
    seed: int = 0
    shuffle_buffer: int = 1000
    """encoded samples held for shuffling (128 px pairs: ~15 kB each)"""
    rays: int | None = None
    """target rays sampled per pair in the workers; None: none"""
    maps: tuple[str, ...] = ("depth", "inst")
    """per-pixel maps to decode when the shards hold them"""
    compact: bool = False
    """deliver images as uint8 and maps as uint16 (convert on the device with expand_compact)"""
    pin_memory: bool = False
    """deliver batches in page-locked memory (when CUDA is available), for fast copies to a GPU"""
    persistent_workers: bool = False
    """keep the DataLoader workers from one epoch to the next (the same batches; no restart)"""

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size}")
        if self.epoch_pairs < 1:
            raise ValueError(f"epoch_pairs must be at least 1, got {self.epoch_pairs}")
        if self.rays is not None and self.rays < 1:
            raise ValueError(f"rays must be at least 1, got {self.rays}")
        unknown = set(self.maps) - set(PAIR_MAPS)
        if unknown:
            raise ValueError(f"unknown maps {sorted(unknown)} (choose from {', '.join(PAIR_MAPS)})")


def _share(n: int, i: int, parts: int) -> range:
    """Part ``i`` of ``parts`` of range(n): contiguous, sizes differing by at most one."""
    return range(n * i // parts, n * (i + 1) // parts)


class PairStream(torch.utils.data.IterableDataset):
    """Batches of one epoch for this rank, split exactly between the DataLoader's workers.

    ``counts``: the pairs of each shard, for reading in order (None: unknown, as for remote
    shards: each reader then reads from the first shard up to its block)."""

    def __init__(self, urls: list[str], cfg: LoaderConfig, counts: list[int] | None = None):
        self.urls, self.cfg, self.counts = list(urls), cfg, counts
        # In shared memory: a worker kept from epoch to epoch (persistent) reads the one set here.
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()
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

    def rank_batches(self, rank: int, world: int) -> range:
        """The batches of rank ``rank``: shuffled, a count shared by all ranks; in order, the
        rank's contiguous run of the epoch's batches (the last one short if need be)."""
        cfg = self.cfg
        if cfg.shuffle:
            return range(max(1, cfg.epoch_pairs // (world * cfg.batch_size)))
        return _share(-(-cfg.epoch_pairs // cfg.batch_size), rank, world)

    def resampled_samples(self, rng: random.Random, pairs: int, watch: NothingDecodes) -> Iterator[dict]:
        """The encoded samples of a reader that will deliver ``pairs``: whole shards drawn
        with replacement, shuffled in a buffer."""
        stream = read_samples(resampled_shards(self.urls, rng), watch)
        # No more buffered than this reader will deliver a few times over (short epochs).
        size = min(self.cfg.shuffle_buffer, 4 * pairs)
        return wds.shuffle(size, initial=size, rng=rng)(stream)

    def __iter__(self):
        cfg = self.cfg
        rank, world = self.rank_world or rank_and_world()
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        batches = _share(len(self.rank_batches(rank, world)), worker, workers)
        if not batches:
            return
        seed = [cfg.seed, self.epoch, rank, worker]
        watch = None  # in order, the stream ends by itself
        if cfg.shuffle:
            watch = NothingDecodes(self.urls)
            stream = self.resampled_samples(random.Random(str(seed)), len(batches) * cfg.batch_size, watch)
        else:
            first = self.rank_batches(rank, world).start + batches.start
            stream = read_block(self.urls, self.counts, first * cfg.batch_size,
                                min((first + len(batches)) * cfg.batch_size, cfg.epoch_pairs))
        if info is None:  # one slab, converted before the next batch fills it
            yield from self._batches(stream, len(batches), SlabRing(1), seed, None, watch)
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
            yield from self._batches(stream, len(batches), ring, seed, worker, watch)
        except (ValueError, OSError) as e:  # bad data: passed on whole, raised as one line (PairLoader)
            yield {"__error__": (type(e), str(e))}

    def _batches(self, stream: Iterable[dict], count: int, ring: SlabRing, seed: list, worker: int | None,
                 watch: NothingDecodes | None) -> Iterator[dict]:
        """Up to ``count`` batches decoded from ``stream``, converted here (``worker`` None) or
        handed to the main process in their slabs; ``watch``: see NothingDecodes."""
        cfg = self.cfg
        pin = cfg.pin_memory and torch.cuda.is_available()
        skipped, reported = [0], 0
        # islice: a batch past this reader's share is never decoded (nor holds a slab).
        batches = decode_into_slabs(stream, cfg, ring, skipped, np.random.default_rng(seed), watch)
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


def as_is(batch: dict) -> dict:
    return batch


PREFETCH_FACTOR = 2  # batches each worker has ready or in the making (torch's default)


class PairLoader:
    """A torch DataLoader over a PairStream with a fixed number of batches per epoch.

    ``len(loader)`` is the batches per epoch on this rank (in order, fewer when corrupt samples
    empty a reader's last batch); ``set_epoch(e)`` reseeds the shuffles (and reaches persistent
    workers); ``close()`` ends the workers now; ``skipped`` counts the samples skipped so far
    (corrupt, or strays holding no pair member). With workers, batches come through reusable
    shared slabs (see SlabRing) and are converted here; a worker's error on bad data is raised
    here as it would be without workers (one line, not torch's traceback of the worker)."""

    def __init__(self, stream: PairStream, num_workers: int, prefetch_factor: int = PREFETCH_FACTOR):
        self.stream, self.num_workers = stream, num_workers
        self.skipped = 0
        # A worker fills one slab while the main process converts another and
        # prefetch_factor - 1 wait in the queue: one more slab than that, and it never waits.
        stream.slabs_per_worker = prefetch_factor + 1
        # Made once: a persistent worker keeps the ones it was started with.
        stream.free_slabs = [torch.multiprocessing.Semaphore(stream.slabs_per_worker) for _ in range(num_workers)]
        kwargs = {"prefetch_factor": prefetch_factor} if num_workers > 0 else {}
        if num_workers > 0:
            kwargs["persistent_workers"] = stream.cfg.persistent_workers
        # Batches are made whole by the stream: the default conversion pass would only cost time.
        # Its own generator: each epoch's iterator draws a seed from it, which from torch's global
        # one would shift what the training loop draws (and a resumed run's draws).
        self.loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=num_workers,
                                                  collate_fn=as_is, generator=torch.Generator(), **kwargs)

    def set_epoch(self, epoch: int) -> None:
        self.stream.epoch = epoch

    def __len__(self) -> int:
        return len(self.stream.rank_batches(*rank_and_world()))

    def __iter__(self):
        stream, cfg = self.stream, self.stream.cfg
        stream.rank_world = rank_and_world()
        free = stream.free_slabs
        reader = SlabReader(free, cfg.compact, cfg.pin_memory and torch.cuda.is_available())
        failed = False  # an error or Ctrl-C, not an epoch's end or a loop left early
        delivered, skipped = 0, self.skipped
        try:
            for batch in self.loader:
                if "__error__" in batch:
                    raise _rebuilt(*batch["__error__"])
                self.skipped += int(batch.pop("__skipped__"))
                if "__key__" in batch:  # not a count alone
                    delivered += 1
                    yield reader.read(batch) if "__slot__" in batch else batch
            if not delivered and self.skipped > skipped:  # in order (shuffled, NothingDecodes ends it sooner)
                raise DatasetError(f"{shards_named(stream.urls)}: none of the {self.skipped - skipped} samples this "
                                   "epoch read decodes (each skipped, see the warnings)")
        except (Exception, KeyboardInterrupt):
            failed = True
            raise
        finally:  # wake workers waiting for a slab, so that they see the loader shut down
            for sem in free:
                for _ in range(stream.slabs_per_worker):
                    sem.release()
            if failed:  # kept workers would read (and warn) on after the error is reported
                self.close()

    def close(self) -> None:
        """End the workers now; persistent ones otherwise live as long as the loader (a closed
        loader starts new ones if iterated again)."""
        iterator = self.loader._iterator  # where torch keeps persistent workers; it has no public way to end them
        if iterator is not None:
            iterator._shutdown_workers()
            self.loader._iterator = None


def _rebuilt(kind: type, message: str) -> Exception:
    """A worker's exception, of its own type where that takes a message alone."""
    try:
        return kind(message)
    except Exception:
        return DatasetError(message)


def shards_named(urls: Sequence[str]) -> str:
    return urls[0] if len(urls) == 1 else f"{urls[0]} and {len(urls) - 1} more shards"


def make_loader(shards, batch_size: int, num_workers: int = 2, shuffle: bool = True, seed: int = 0,
                split: str = "train", rays: int | None = None, epoch_pairs: int | None = None,
                shuffle_buffer: int = 1000, maps: Sequence[str] = ("depth", "inst"),
                compact: bool = False, pin_memory: bool = False, persistent_workers: bool = False) -> PairLoader:
    """A loader of pair batches from ``shards`` (see ``resolve_shards``).

    Batches are dicts: src, tgt (B, 3, H, W) float32 in [0, 1]; K_src, K_tgt (B, 3, 3);
    src_cam2world, tgt_cam2world (B, 4, 4); __key__ and __url__ (lists); when the shards hold
    them, src_depth, tgt_depth (B, H, W) metres and src_inst, tgt_inst (B, H, W) int64; with
    ``rays``, rays_o, rays_d, rays_rgb (B, R, 3), rays_uv (B, R, 2), rays_depth (B, R).
    ``compact=True`` delivers src, tgt as uint8 and depth (millimetres) and ids as uint16, a
    quarter of the bytes to pass between processes and to a GPU; ``expand_compact(batch)``
    converts on the device.
    ``shuffle=True`` (training): resampled shards, every rank the same number of full batches
    of ``epoch_pairs`` (see the module's docstring). ``shuffle=False`` (evaluation): the first
    ``epoch_pairs`` pairs in order, each exactly once, whatever the workers and ranks; the last
    batch may be short, and under DDP ranks may get a batch fewer than others: run no
    collective per batch (gather results after the loop).
    ``epoch_pairs`` defaults to the pairs the shards hold: from their manifest, or counted from
    the headers of local tars; remote shards need it given (in order: the pairs they hold, read
    from the first shard by every reader). ``pin_memory`` allocates batches page-locked (when
    CUDA is available). ``persistent_workers`` keeps the workers from one epoch to the next
    (``set_epoch`` reaches them; the same batches as without)."""
    urls, counts = resolve_shards(shards, split)
    if num_workers < 0:
        raise ValueError(f"num_workers must be at least 0, got {num_workers}")
    if epoch_pairs is None or not shuffle:
        counts = count_pairs(urls, counts)
    known = None if None in counts else counts
    total = None if known is None else sum(known)
    named = shards_named(urls)
    if total == 0:
        raise DatasetError(f"{named}: the shards hold no pairs")
    if epoch_pairs is None:
        if total is None:
            remote = next(url for url, n in zip(urls, counts) if n is None)
            raise ValueError(f"epoch_pairs is needed: {remote} is not a local file, its pairs cannot be counted")
        epoch_pairs = total
    if not shuffle and total is not None and epoch_pairs > total:
        raise ValueError(f"epoch_pairs {epoch_pairs} is more than the {total} pairs in {named} (in order, each comes once)")
    cfg = LoaderConfig(batch_size=batch_size, epoch_pairs=epoch_pairs, shuffle=shuffle, seed=seed,
                       shuffle_buffer=shuffle_buffer, rays=rays, maps=tuple(maps), compact=compact,
                       pin_memory=pin_memory, persistent_workers=persistent_workers)
    return PairLoader(PairStream(urls, cfg, known), num_workers=num_workers)

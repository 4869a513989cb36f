"""The dataset and the loader: one epoch's batches for this rank, split between DataLoader
workers, converted out of shared slabs in the main process.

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

import dataclasses
import itertools
import random
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch
import webdataset as wds

from nrc_data.contract.fields import DEFAULT_MAPS, PAIR_MAPS
from nrc_data.run.errors import ConfigError, DatasetError
from nrc_data.run.typed import check_ranges

from .cache import RemoteShards, check_cache, default_cache_dir
from .catalog import PairCatalog, RemotePairs, catalog_of, remote_index, wanted_members
from .decode import BatchEnd, decode_into_slabs
from .order import SAMPLINGS, PairGenerator, StreamState, epoch_order, rank_slice
from .shards import Shards, count_pairs, find_shards
from .slabs import SlabReader, SlabRing, convert_slab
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


def as_is(batch: dict) -> dict:
    return batch


def _ignore_ctrl_c(worker: int) -> None:
    """In a worker: Ctrl-C (sent to the terminal's whole process group) is the main process's to
    act on. It ends the workers (``close``), or lets a training loop finish its step and save;
    a worker it killed would end the epoch in an error first."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


PREFETCH_FACTOR = 2  # batches each worker has ready or in the making (torch's default)


class PairLoader:
    """A torch DataLoader over a PairStream with a fixed number of batches per epoch.

    ``len(loader)`` is the batches an iteration yields on this rank: an epoch's, from where it
    starts (in order, fewer when corrupt samples empty a reader's last batch); ``set_epoch(e)``
    starts epoch e from its first batch (and reaches persistent workers); ``state_dict()`` /
    ``load_state_dict()`` say and set where a shuffled stream stands (the epoch and the global
    batches consumed, counted as batches are handed out); ``close()`` ends the workers now;
    ``skipped`` counts the samples skipped so far (corrupt, or strays holding no pair member).
    With workers, batches come through reusable shared slabs (see SlabRing) and are converted
    here; a worker's error on bad data is raised here as it would be without workers (one
    line, not torch's traceback of the worker)."""

    def __init__(self, stream: PairStream, num_workers: int, prefetch_factor: int = PREFETCH_FACTOR,
                 manifest_sha256: str | None = None):
        self.stream, self.num_workers = stream, num_workers
        self.manifest_sha256 = manifest_sha256
        self.skipped = 0
        self.consumed = 0  # batches of this epoch handed out since its start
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
        if num_workers > 0:
            kwargs["worker_init_fn"] = _ignore_ctrl_c
        self.loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=num_workers,
                                                  collate_fn=as_is, generator=torch.Generator(), **kwargs)

    @property
    def epoch(self) -> int:
        return self.stream.epoch

    def set_epoch(self, epoch: int) -> None:
        self.stream.epoch, self.stream.start, self.consumed = epoch, 0, 0

    def state_dict(self) -> dict:
        """Where the stream stands, for a checkpoint: seed, epoch, global batches consumed, the
        order's settings and what it reads (see order.StreamState); an epoch read to its end
        stands at the next one's start."""
        stream, cfg = self.stream, self.stream.cfg
        epoch, batches = stream.epoch, stream.start + self.consumed
        if batches >= stream.epoch_batches(rank_and_world()[1]):
            epoch, batches = epoch + 1, 0
        return self._state(epoch, batches).to_dict()

    def load_state_dict(self, state: dict, where: str = "loader state") -> None:
        """Continue the stream ``state`` (from ``state_dict``) describes, on any workers and any
        world size that keeps its global batch size: DatasetError in one line where the data,
        seed or order settings differ. A resampled stream resumes at the start of its next
        epoch (its readers' positions depend on the workers)."""
        saved = StreamState.from_dict(state, where)
        saved.check_resumes(self._state(saved.epoch, saved.batches), where)
        if saved.sampling == "resample" and saved.batches:
            self.set_epoch(saved.epoch + 1)
        else:
            self.set_epoch(saved.epoch)
            self.stream.start = saved.batches

    def _state(self, epoch: int, batches: int) -> StreamState:
        stream, cfg = self.stream, self.stream.cfg
        return StreamState(seed=cfg.seed, epoch=epoch, batches=batches,
                           global_batch=cfg.batch_size * rank_and_world()[1], sampling=cfg.sampling,
                           shuffle_block=cfg.shuffle_block, pairs=stream.pairs, manifest_sha256=self.manifest_sha256)

    def __len__(self) -> int:
        return len(self.stream.rank_batches(*rank_and_world()))

    def __iter__(self):
        stream, cfg = self.stream, self.stream.cfg
        stream.rank_world = rank_and_world()
        free = stream.free_slabs
        reader = SlabReader(free, cfg.compact, cfg.pin_memory and torch.cuda.is_available())
        self.consumed = 0
        failed = False  # an error or Ctrl-C, not an epoch's end or a loop left early
        delivered, skipped = 0, self.skipped
        try:
            for batch in self.loader:
                if "__error__" in batch:
                    raise _rebuilt(*batch["__error__"])
                self.skipped += int(batch.pop("__skipped__"))
                if "__key__" in batch:  # not a count alone
                    delivered += 1
                    batch = reader.read(batch) if "__slot__" in batch else batch
                    self.consumed += 1
                    yield batch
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


REMOTE_SHUFFLE_BLOCK = 16  # exact epochs from remote shards: shards per block of the order (see order.py)
RESAMPLED_HELD = 2  # remote shards a reader holds at once reading whole shards: the one read, the next


def make_loader(shards, batch_size: int, num_workers: int = 2, shuffle: bool = LoaderConfig.shuffle,
                seed: int = LoaderConfig.seed, split: str = "train", rays: int | None = LoaderConfig.rays,
                epoch_pairs: int | None = LoaderConfig.epoch_pairs, shuffle_buffer: int = LoaderConfig.shuffle_buffer,
                maps: Sequence[str] = LoaderConfig.maps, compact: bool = LoaderConfig.compact,
                pin_memory: bool = LoaderConfig.pin_memory, persistent_workers: bool = LoaderConfig.persistent_workers,
                sampling: str = LoaderConfig.sampling, shuffle_block: int | None = LoaderConfig.shuffle_block,
                cache_dir=None, cache_limit: int | None = None) -> PairLoader:
    """A loader of pair batches from ``shards`` (see ``find_shards``).

    ``num_workers``, ``split`` and the cache's two aside, each setting is LoaderConfig's field of its name,
    with the field's default.

    Batches are dicts: src, tgt (B, 3, H, W) float32 in [0, 1]; K_src, K_tgt (B, 3, 3);
    src_cam2world, tgt_cam2world (B, 4, 4); __key__ and __url__ (lists); when the shards hold
    them, src_depth, tgt_depth (B, H, W) metres and src_inst, tgt_inst (B, H, W) int64 (any other
    map of ``maps`` as the field table batches it: contract/fields.py); with
    ``rays``, rays_o, rays_d, rays_rgb (B, R, 3), rays_uv (B, R, 2), rays_depth (B, R).
    ``compact=True`` delivers src, tgt as uint8 and depth (millimetres) and ids as uint16, a
    quarter of the bytes to pass between processes and to a GPU; ``expand_compact(batch)``
    converts on the device.
    ``shuffle=True`` (training): ``sampling="exact"``, every pair once an epoch in an order
    that depends on (seed, epoch) alone, the same global batches on any workers and world size
    (local shards: read by offset; ``shuffle_block``: see LoaderConfig); ``"resample"``, shards
    drawn with replacement, ``epoch_pairs`` a rank's share (see the module's docstring). Every
    rank gets the same number of full batches. ``shuffle=False`` (evaluation): the first
    ``epoch_pairs`` pairs in order, each exactly once, whatever the workers and ranks; the last
    batch may be short, and under DDP ranks may get a batch fewer than others: run no
    collective per batch (gather results after the loop).
    ``epoch_pairs`` (resample, in order) defaults to the pairs the shards hold: from their
    manifest, or counted from the headers of local tars; shards no manifest lists that are not
    local files need it given (in order: the pairs they hold, read from the first shard by
    every reader). ``pin_memory`` allocates batches page-locked (when CUDA is available).
    ``persistent_workers`` keeps the workers from one epoch to the next (``set_epoch`` reaches
    them; the same batches as without).
    Remote shards (s3://, gs://, http(s)://) are fetched whole into the cache ``cache_dir``
    (default: ``default_cache_dir()``), shared by the machine's readers, holding at most
    ``cache_limit`` bytes (None: no limit); see cache.py. Exact epochs from them take the
    block-shuffled order (``shuffle_block``, default REMOTE_SHUFFLE_BLOCK): the same batches
    as a local copy of the shards with that ``shuffle_block``."""
    found = find_shards(shards, split)
    urls, counts = found.urls, found.counts
    if num_workers < 0:
        raise ValueError(f"num_workers must be at least 0, got {num_workers}")
    if cache_limit is not None and cache_limit < 1:
        raise ValueError(f"cache_limit must be at least 1 (bytes), got {cache_limit}")
    cfg = LoaderConfig(batch_size=batch_size, epoch_pairs=epoch_pairs, shuffle=shuffle, sampling=sampling,
                       shuffle_block=shuffle_block, seed=seed, shuffle_buffer=shuffle_buffer, rays=rays,
                       maps=tuple(maps), compact=compact, pin_memory=pin_memory,
                       persistent_workers=persistent_workers)
    remote = RemoteShards(found.remote, Path(cache_dir) if cache_dir else default_cache_dir(), cache_limit) \
        if found.remote else None
    named = shards_named(urls)
    if cfg.exact:
        if epoch_pairs is not None:
            raise ValueError("epoch_pairs applies to sampling='resample' and to reading in order: an exact epoch "
                             "is every pair of the shards")
        if remote is None:
            catalog, sha256 = catalog_of(urls, wanted_members(cfg.maps))
        else:
            cfg = dataclasses.replace(cfg, shuffle_block=cfg.shuffle_block or REMOTE_SHUFFLE_BLOCK)
            catalog, sha256 = remote_pairs(found, remote, cfg)
            check_cache(remote, held_at_once=catalog.window)
        if not len(catalog):
            raise DatasetError(f"{named}: the shards hold no pairs")
        world = rank_and_world()[1]
        if len(catalog) < batch_size * world:
            raise DatasetError(f"{named}: {len(catalog)} pairs, fewer than one global batch of {batch_size * world} "
                               f"({batch_size} per rank x {world} rank(s)): an exact epoch would hold no batch")
        loader = PairLoader(PairStream(urls, cfg, catalog.counts, catalog, remote), num_workers,
                            manifest_sha256=sha256)
        loader.skipped = len(catalog.strays)  # left out of the catalog, once (and warned of)
        return loader
    if remote is not None:
        check_cache(remote, held_at_once=RESAMPLED_HELD)
    if epoch_pairs is None or not shuffle:
        counts = count_pairs(urls, counts)
    known = None if None in counts else counts
    total = None if known is None else sum(known)
    if total == 0:
        raise DatasetError(f"{named}: the shards hold no pairs")
    if epoch_pairs is None:
        if total is None:
            unknown = next(url for url, n in zip(urls, counts) if n is None)
            raise ValueError(f"epoch_pairs is needed: {unknown} is not a local file and no pair dataset's manifest "
                             "lists it, its pairs cannot be counted")
        epoch_pairs = total
    if not shuffle and total is not None and epoch_pairs > total:
        raise ValueError(f"epoch_pairs {epoch_pairs} is more than the {total} pairs in {named} (in order, each comes once)")
    cfg = dataclasses.replace(cfg, epoch_pairs=epoch_pairs)
    return PairLoader(PairStream(urls, cfg, known, remote=remote), num_workers=num_workers)


def remote_pairs(found: Shards, remote: RemoteShards, cfg: LoaderConfig) -> tuple[RemotePairs, str | None]:
    """The pairs of remote shards for exact epochs, numbered by their manifest's counts, and
    that manifest's sha256 where they are shards of one pair dataset; DatasetError in one line
    for a shard among them that is local, or that no manifest lists (its pairs unknown)."""
    for url, n in zip(found.urls, found.counts):
        if url not in found.remote:
            raise DatasetError(f"{url}: a local shard among remote ones: exact epochs read remote shards through the "
                               "cache and local ones by offset, not both in one loader")
        if n is None:
            raise DatasetError(f"{url}: no pair dataset's manifest lists it, so its pairs are unknown: exact epochs "
                               "need them (give the pair dataset's URL, or sampling='resample' with epoch_pairs)")
    datasets = {shard.dataset for shard in found.remote.values()}
    dataset = datasets.pop() if len(datasets) == 1 else None
    members = wanted_members(cfg.maps)
    # Shards of one pair dataset: their members' offsets from its index, fetched once, as a
    # local copy's (each reader would otherwise walk each shard's headers, ~0.14 ms a pair).
    index = remote_index(*next(iter(found.datasets.items())), found.urls, found.counts, members) \
        if len(found.datasets) == 1 else None
    return RemotePairs(remote, found.urls, found.counts, members, window=2 * cfg.shuffle_block, index=index), dataset

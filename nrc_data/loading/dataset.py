"""The loader: a torch DataLoader over a PairStream (stream.py), one epoch's batches for this
rank converted out of shared slabs in the main process, its position saved and restored
(``state_dict``), and ``make_loader``, which finds the shards (local or remote, through the
cache) and builds it. The orders an epoch takes are stream.py's.
"""

from __future__ import annotations

import dataclasses
import signal
from pathlib import Path
from typing import Sequence

import torch

from nrc_data.run.errors import DatasetError

from .cache import RemoteShards, check_cache, default_cache_dir
from .catalog import RemotePairs, catalog_of, remote_index, wanted_members
from .order import StreamState
from .shards import Shards, count_pairs, find_shards
from .slabs import SlabReader
from .stream import LoaderConfig, PairStream, rank_and_world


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
        stream = self.stream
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
    # Shards of one pair dataset: their members' offsets from its index, fetched once a machine,
    # as a local copy's (each reader would otherwise walk each shard's headers, ~0.14 ms a pair).
    index = remote_index(*next(iter(found.datasets.items())), found.urls, found.counts, members,
                         remote.cache_dir) if len(found.datasets) == 1 else None
    return RemotePairs(remote, found.urls, found.counts, members, window=2 * cfg.shuffle_block, index=index), dataset

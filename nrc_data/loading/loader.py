"""The streaming loader: pair shards to training batches, on one process, many workers or many
ranks (torchrun / DDP).

A pipeline of small stages, webdataset style, each a generator over samples:

    shards (resampled, or a reader's block in order) -> read_samples -> shuffle (encoded) ->
        decode_into_slabs (each pair decoded straight into its row of a reusable batch buffer,
        rays sampled) -> converted to the batch types (in a worker: by the main process)

A reader is one DataLoader worker of one rank (or the rank itself without workers).

Shuffled (training): resampled shards with a fixed epoch length. Every reader draws shards at
random, with replacement, from the whole list with its own generator (seed, epoch, rank,
worker), and yields an exact share of the rank's batches. So every rank gets data and all ranks
yield the same number of full batches whatever the number and sizes of the shards: no rank
runs dry and hangs a collective. The price: within one epoch a pair may come twice and another
not at all.

In order (evaluation): every pair exactly once. The pairs are numbered in order (shards in
order, samples in shard order; the counts per shard come from the manifest or the tar headers)
and cut into batches, the last one short; each rank takes a contiguous run of whole batches
(ranks differ by at most one batch), split contiguously between its workers, and each reader
reads only the shards its pairs lie in, skipping the samples outside its block.
"""

from __future__ import annotations

import glob
import itertools
import json
import random
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import orjson
import torch
import webdataset as wds

from nrc_data.contract.codecs import ImageShapeError, decode_image, decode_png16
from nrc_data.contract.fields import DEPTH_SCALE, PAIR_CAMERAS, PAIR_FIELDS, PAIR_IMAGES, PAIR_MAPS, RECORD
from nrc_data.contract.manifest import load_manifest
from nrc_data.contract.tar import TarFormatError, count_samples, iter_samples_in
from nrc_data.geometry.camera import pixel_rays
from nrc_data.run.errors import DatasetError

from .slabs import SlabReader, SlabRing, convert_slab, expand_compact, mixed_sizes_error, store_row

__all__ = ["expand_compact", "make_loader", "resolve_shards"]  # expand_compact: see slabs.py


class CorruptSample(ValueError):
    """A sample whose bytes do not decode: skipped and counted, never delivered."""


class MixedSizes(Exception):
    """A pair whose field ``name`` (``found``: shape and dtype) does not fit its batch's slab."""

    def __init__(self, name: str, found: str):
        super().__init__(name, found)
        self.name, self.found = name, found


# --- shard lists --------------------------------------------------------------------------------

def resolve_shards(spec, split: str = "train") -> tuple[list[str], list[int | None]]:
    """Shard URLs of ``spec`` and, per shard, the pairs it holds when its pair dataset's manifest
    says so (None otherwise; ``count_pairs`` counts local tars from their headers).

    ``spec``: a pair dataset directory (its ``split`` shards), a brace pattern
    (``pairs-{000000..000009}.tar``), a glob, a path or any URL webdataset opens (``pipe:``,
    fsspec), or a list of those."""
    if isinstance(spec, (list, tuple)):
        urls, counts = [], []
        for item in spec:
            u, c = resolve_shards(item, split)
            urls += u
            counts += c
        return _nonempty(urls, spec), counts
    spec = str(spec)
    path = Path(spec)
    if path.is_dir():
        manifest = load_manifest(path, kind="pairs")
        entries = [e for e in manifest["shards"] if e["path"].split("/")[0] == split]
        if not entries:
            raise DatasetError(f"{path}: no shards in split {split!r} (splits: {', '.join(manifest['splits'])})")
        return [str(path / e["path"]) for e in entries], [e["samples"] for e in entries]
    if "{" in spec and ".." in spec:
        urls = list(wds.shardlists.expand_urls(spec))
    elif _is_local(spec) and any(c in spec for c in "*?["):
        urls = sorted(glob.glob(spec))
    elif _is_local(spec) and not path.exists():
        raise DatasetError(f"{spec}: no such shard or pair dataset directory")
    else:
        urls = [spec]
    return _nonempty(urls, spec), [_count_from_manifest(url) for url in urls]


def _is_local(url: str) -> bool:
    return "://" not in url and not url.startswith("pipe:")


def _nonempty(urls: list[str], spec) -> list[str]:
    if not urls:
        raise DatasetError(f"{spec}: matches no shards")
    return urls


def _count_from_manifest(url: str) -> int | None:
    """Pairs in a local shard, from the manifest of the pair dataset it lies in."""
    path = Path(url)
    manifest = path.parent.parent / "manifest.json"
    if not path.is_file() or not manifest.is_file():
        return None
    entries = {e["path"]: e["samples"] for e in json.loads(manifest.read_text()).get("shards", [])}
    return entries.get(f"{path.parent.name}/{path.name}")


def count_pairs(urls: Sequence[str], counts: Sequence[int | None]) -> list[int | None]:
    """``counts`` with the unknown ones of local files counted from their tar headers (fast: the
    data is never read); None stays for remote shards."""
    return [count_samples(url) if n is None and _is_local(url) and Path(url).is_file() else n
            for url, n in zip(urls, counts)]


# --- stages ------------------------------------------------------------------------------------

def resampled_shards(urls: Sequence[str], rng: random.Random) -> Iterator[str]:
    """Endless shard URLs, drawn with replacement."""
    while True:
        yield urls[rng.randrange(len(urls))]


class NothingDecodes:
    """Watches an endless (resampled) stream for shards that can never deliver a pair: once every
    one of its shards has been read and found empty, or holding only samples that were skipped
    as corrupt, and no pair was decoded meanwhile, DatasetError (the stream would otherwise skip
    them for ever). Shards do not change, so a key is counted once however often it is read."""

    def __init__(self, urls: Sequence[str]):
        self.urls = set(urls)
        self.decoded = False  # a pair decoded: the stream delivers, watching ends
        self.samples: dict[str, int] = {}  # url -> samples a read of it yields
        self.corrupt: dict[str, set[str]] = {}  # url -> keys skipped as corrupt
        self.dead: set[str] = set()  # shards known to hold no sample that decodes

    def read(self, url: str, samples: int) -> None:
        """A read of ``url`` ended after ``samples`` samples."""
        self.samples[url] = samples
        self._check(url)

    def skipped(self, sample: dict) -> None:
        """``sample`` did not decode."""
        if not self.decoded:
            self.corrupt.setdefault(sample["__url__"], set()).add(sample["__key__"])
            self._check(sample["__url__"])

    def good(self) -> None:
        if not self.decoded:
            self.decoded, self.corrupt = True, {}

    def _check(self, url: str) -> None:
        if self.decoded or url not in self.samples or len(self.corrupt.get(url, ())) < self.samples[url]:
            return
        self.dead.add(url)
        if self.dead >= self.urls:
            named = ", ".join(sorted(self.dead)[:3]) + (", ..." if len(self.dead) > 3 else "")
            what = " decodes; each is empty, damaged or holds only corrupt samples" if self.corrupt else \
                ", each empty or damaged"
            raise DatasetError(f"no sample in any of the {len(self.dead)} shards{what}: {named}")


def read_samples(urls: Iterable[str], watch: NothingDecodes | None = None) -> Iterator[dict]:
    """Samples (key, url, field -> bytes) of each shard, read whole and split by a lean tar
    parser (tarfile's costs as much as decoding at 128 px). A damaged shard is reported and
    left after its last good sample. ``watch`` hears how many samples each read yielded."""
    for url in urls:
        try:
            with wds.gopen(url) as stream:
                buf = stream.read()
        except OSError as e:
            raise DatasetError(f"{url}: cannot read shard ({e})") from None
        n = 0
        try:
            for key, members in iter_samples_in(buf, url):
                sample = {"__key__": key, "__url__": url}
                for field, offset, size in members:
                    sample[field] = buf[offset:offset + size]
                n += 1
                yield sample
        except TarFormatError as e:
            warnings.warn(f"{e}; skipping the rest of the shard", stacklevel=2)
        if watch is not None:
            watch.read(url, n)


def read_block(urls: Sequence[str], counts: Sequence[int] | None, start: int, stop: int) -> Iterator[dict]:
    """Samples ``start`` to ``stop`` of the shards' samples in order: only the shards they lie
    in are read (``counts``: each shard's samples), the samples outside skipped; without
    ``counts``, the shards are read from the first. A shard that delivers fewer samples than
    counted (damaged) shifts nothing: its block just comes short."""
    if counts is None:
        yield from itertools.islice(read_samples(urls), start, stop)
        return
    first = 0
    for url, n in zip(urls, counts):
        lo, hi = max(start, first) - first, min(stop, first + n) - first
        if lo < hi:
            yield from itertools.islice(read_samples([url]), lo, hi)
        first += n


DECODED_FIELDS = (*PAIR_FIELDS, *PAIR_CAMERAS)  # by decode_pair
# A field's member may carry any image extension, or none (plain WebDataset tars made elsewhere).
_MEMBER_NAMES = {name: (f"{name}.jpg", f"{name}.png", name) for name in (*PAIR_FIELDS, RECORD)}


def _field(sample: dict, name: str, required: bool) -> bytes | None:
    for key in _MEMBER_NAMES[name]:
        if key in sample:
            return sample[key]
    if required:
        raise DatasetError(f"{sample['__url__']}: sample {sample['__key__']} lacks its {name} field")
    return None


def decode_pair(sample: dict, maps: Sequence[str] = ("depth", "inst"), out: dict[str, np.ndarray] | None = None) -> dict:
    """One encoded pair sample to arrays, as decoded (raises CorruptSample on undecodable
    bytes): src, tgt (H, W, 3) uint8; K_src, K_tgt (3, 3) and src_cam2world, tgt_cam2world
    (4, 4) float32; and for each of ``maps`` the sample holds, src_depth, tgt_depth, src_inst,
    tgt_inst (H, W) uint16 (converted to the batch's types out of a slab, see slabs.py).

    With ``out`` (field -> array, a slab's row), the fields it names are decoded straight into
    its arrays (MixedSizes if an image or map has another shape)."""
    images = [_field(sample, name, required=True) for name in PAIR_IMAGES]
    text = _field(sample, RECORD, required=True)
    out = out or {}
    pair = {"__key__": sample["__key__"], "__url__": sample["__url__"]}
    name = ""
    try:
        record = orjson.loads(text)
        for name, data in zip(PAIR_IMAGES, images):
            pair[name] = decode_image(data, out.get(name))
        for m in maps:
            for name in PAIR_MAPS[m]:
                data = _field(sample, name, required=False)
                if data is not None:
                    pair[name] = decode_png16(data, out.get(name))
        for name, shape in PAIR_CAMERAS.items():
            pair[name] = value = np.array(record[name], np.float32)
            if value.shape != shape:
                raise ValueError(f"{name} of shape {value.shape}, not {shape}")
            if name in out:
                out[name][...] = value
    except ImageShapeError as e:
        raise MixedSizes(name, f"{e.shape} {out[name].dtype}") from None
    except (ValueError, KeyError, TypeError, RuntimeError) as e:  # simplejpeg raises ValueError
        raise CorruptSample(f"{sample['__url__']}: sample {sample['__key__']}: {e}") from None
    return pair


def add_rays(pair: dict, n_rays: int, rng: np.random.Generator) -> None:
    """Add ``n_rays`` target rays to a decoded pair, pixels drawn without replacement: rays_o,
    rays_d (R, 3) (origins, unit directions, world), rays_rgb (R, 3) in [0, 1], rays_uv (R, 2)
    pixel indices (column, row), and rays_depth (R,) z-depth in metres when the target has depth."""
    h, w, _ = pair["tgt"].shape
    if n_rays > h * w:
        raise ValueError(f"{pair['__url__']}: sample {pair['__key__']}: {n_rays} rays per pair is more than its "
                         f"target image's {h} x {w} = {h * w} pixels")
    flat = rng.choice(h * w, size=n_rays, replace=False)
    v, u = np.divmod(flat, w)
    origins, dirs = pixel_rays(pair["K_tgt"].astype(np.float64), pair["tgt_cam2world"].astype(np.float64), u, v)
    pair["rays_o"], pair["rays_d"] = origins.astype(np.float32), dirs.astype(np.float32)
    pair["rays_rgb"] = pair["tgt"][v, u].astype(np.float32) / 255.0
    pair["rays_uv"] = np.stack([u, v], -1).astype(np.int64)
    if "tgt_depth" in pair:
        pair["rays_depth"] = pair["tgt_depth"][v, u].astype(np.float32) * DEPTH_SCALE


def decode_into_slabs(samples: Iterable[dict], cfg: LoaderConfig, ring: SlabRing, skipped: list[int],
                      rng: np.random.Generator, watch: NothingDecodes | None = None) -> Iterator[dict]:
    """Batches of ``cfg.batch_size`` pairs, each decoded straight into its row of a slab of
    ``ring`` (copying decoded pairs into the slab cost ~10% of the loader's time at 128 px);
    the batch's first pair, decoded on its own, sets the slab's layout. With ``cfg.rays``, rays
    are sampled from each pair. Corrupt samples are skipped, counted in ``skipped[0]`` and
    reported with a warning naming the sample and its shard (and told ``watch``, as are the
    pairs that decode). Yields keys, URLs and the slot;
    a finite ``samples`` ends with a short batch (its slab's first rows) if need be."""
    keys: list[str] = []
    urls: list[str] = []
    slot, slab, in_place, copied = 0, {}, [], []  # set by each batch's first pair
    for sample in samples:
        row = len(keys)
        try:
            pair = decode_pair(sample, cfg.maps, {name: slab[name][row] for name in in_place} if row else None)
        except CorruptSample as e:
            skipped[0] += 1
            warnings.warn(f"skipping corrupt sample: {e}", stacklevel=2)
            if watch is not None:
                watch.skipped(sample)
            continue
        except MixedSizes as e:
            raise mixed_sizes_error(sample, e.name, e.found, keys[0], slab[e.name]) from None
        if watch is not None:
            watch.good()
        if cfg.rays:
            add_rays(pair, cfg.rays, rng)
        if not row:
            slot, slab = ring.acquire(pair, cfg.batch_size)
            in_place = [name for name in DECODED_FIELDS if name in slab]
            copied = [name for name in slab if name not in in_place]  # rays
        store_row(pair, slab, row, keys[0] if keys else pair["__key__"], copied if row else slab)
        keys.append(pair["__key__"])
        urls.append(pair["__url__"])
        if len(keys) == cfg.batch_size:
            yield {"__key__": keys, "__url__": urls, "__slot__": slot}
            keys, urls = [], []
    if keys:
        yield {"__key__": keys, "__url__": urls, "__slot__": slot}


# --- the dataset and the loader ----------------------------------------------------------------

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
        self.urls, self.cfg, self.epoch, self.counts = list(urls), cfg, 0, counts
        # Set in the main process before workers start: they do not see its process group.
        self.rank_world: tuple[int, int] | None = None
        # Per worker, a semaphore counting its free slabs (set by PairLoader).
        self.free_slabs: list | None = None
        self.slabs_per_worker = 1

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
        ring = SlabRing(self.slabs_per_worker, shared=True, free=self.free_slabs[worker])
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


def as_is(batch: dict) -> dict:
    return batch


PREFETCH_FACTOR = 2  # batches each worker has ready or in the making (torch's default)


class PairLoader:
    """A torch DataLoader over a PairStream with a fixed number of batches per epoch.

    ``len(loader)`` is the batches per epoch on this rank (in order, fewer when corrupt samples
    empty a reader's last batch); ``set_epoch(e)`` reseeds the shuffles; ``skipped`` counts the
    corrupt samples skipped so far. With workers, batches come through reusable shared slabs
    (see SlabRing) and are converted here; a worker's error on bad data is raised here as it
    would be without workers (one line, not torch's traceback of the worker)."""

    def __init__(self, stream: PairStream, num_workers: int, prefetch_factor: int = PREFETCH_FACTOR):
        self.stream, self.num_workers = stream, num_workers
        self.skipped = 0
        # A worker fills one slab while the main process converts another and
        # prefetch_factor - 1 wait in the queue: one more slab than that, and it never waits.
        stream.slabs_per_worker = prefetch_factor + 1
        kwargs = {"prefetch_factor": prefetch_factor} if num_workers > 0 else {}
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
        free = [torch.multiprocessing.Semaphore(stream.slabs_per_worker) for _ in range(self.num_workers)]
        stream.free_slabs = free
        reader = SlabReader(free, cfg.compact, cfg.pin_memory and torch.cuda.is_available())
        try:
            for batch in self.loader:
                if "__error__" in batch:
                    raise _rebuilt(*batch["__error__"])
                self.skipped += int(batch.pop("__skipped__"))
                yield reader.read(batch) if "__slot__" in batch else batch
        finally:  # wake workers waiting for a slab, so that they see the loader shut down
            for sem in free:
                for _ in range(stream.slabs_per_worker):
                    sem.release()


def _rebuilt(kind: type, message: str) -> Exception:
    """A worker's exception, of its own type where that takes a message alone."""
    try:
        return kind(message)
    except Exception:
        return DatasetError(message)


def make_loader(shards, batch_size: int, num_workers: int = 2, shuffle: bool = True, seed: int = 0,
                split: str = "train", rays: int | None = None, epoch_pairs: int | None = None,
                shuffle_buffer: int = 1000, maps: Sequence[str] = ("depth", "inst"),
                compact: bool = False, pin_memory: bool = False) -> PairLoader:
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
    CUDA is available)."""
    urls, counts = resolve_shards(shards, split)
    if num_workers < 0:
        raise ValueError(f"num_workers must be at least 0, got {num_workers}")
    if epoch_pairs is None or not shuffle:
        counts = count_pairs(urls, counts)
    known = None if None in counts else counts
    total = None if known is None else sum(known)
    named = urls[0] if len(urls) == 1 else f"{urls[0]} and {len(urls) - 1} more shards"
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
                       pin_memory=pin_memory)
    return PairLoader(PairStream(urls, cfg, known), num_workers=num_workers)

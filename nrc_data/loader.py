"""The streaming loader: pair shards to training batches, on one process, many workers or many
ranks (torchrun / DDP).

A pipeline of small stages, webdataset style, each a generator over samples:

    shard_stream -> read_samples -> shuffle (encoded) -> decode_pairs -> sample_rays
        -> batch_into_slabs -> converted to the batch types (in a worker: by the main process)

Epochs: resampled shards with a fixed epoch length. Every (rank, worker) draws shards at random,
with replacement, from the whole list with its own generator (seed, epoch, rank, worker), and
yields an exact share of the rank's batches. So every rank gets data and all ranks yield the
same number of batches whatever the number and sizes of the shards: no rank runs dry and hangs
a collective. The price: within one epoch a pair may come twice and another not at all.
"""

from __future__ import annotations

import glob
import itertools
import json
import random
import warnings
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import orjson
import simplejpeg
import torch
import webdataset as wds

from .camera import pixel_rays
from .frames import DEPTH_SCALE, DatasetError, decode_png16, decode_rgb, load_manifest
from .slabs import IMAGE_FIELDS, MAP_FIELDS, SlabReader, SlabRing, convert_slab, expand_compact, store_row
from .tar import TarFormatError, iter_members_in, split_member_name

__all__ = ["expand_compact", "make_loader", "resolve_shards"]  # expand_compact: see slabs.py


class CorruptSample(ValueError):
    """A sample whose bytes do not decode: skipped and counted, never delivered."""


# --- shard lists --------------------------------------------------------------------------------

def resolve_shards(spec, split: str = "train") -> tuple[list[str], int | None]:
    """Shard URLs of ``spec`` and, when a manifest says so, how many pairs they hold.

    ``spec``: a pair dataset directory (its ``split`` shards), a brace pattern
    (``pairs-{000000..000009}.tar``), a glob, a path or any URL webdataset opens (``pipe:``,
    fsspec), or a list of those."""
    if isinstance(spec, (list, tuple)):
        urls, counts = [], []
        for item in spec:
            u, c = resolve_shards(item, split)
            urls += u
            counts.append(c)
        return _nonempty(urls, spec), (None if None in counts else sum(counts))
    spec = str(spec)
    path = Path(spec)
    if path.is_dir():
        manifest = load_manifest(path, kind="pairs")
        entries = [e for e in manifest["shards"] if e["path"].split("/")[0] == split]
        if not entries:
            raise DatasetError(f"{path}: no shards in split {split!r} (splits: {', '.join(manifest['splits'])})")
        return [str(path / e["path"]) for e in entries], sum(e["samples"] for e in entries)
    if "{" in spec and ".." in spec:
        urls = list(wds.shardlists.expand_urls(spec))
    elif "://" not in spec and not spec.startswith("pipe:") and any(c in spec for c in "*?["):
        urls = sorted(glob.glob(spec))
    elif "://" not in spec and not spec.startswith("pipe:") and not path.exists():
        raise DatasetError(f"{spec}: no such shard or pair dataset directory")
    else:
        urls = [spec]
    return _nonempty(urls, spec), _count_from_manifest(urls)


def _nonempty(urls: list[str], spec) -> list[str]:
    if not urls:
        raise DatasetError(f"{spec}: matches no shards")
    return urls


def _count_from_manifest(urls: list[str]) -> int | None:
    """Pairs in local shards, from the manifest of the pair dataset they lie in."""
    total = 0
    for url in urls:
        path = Path(url)
        manifest = path.parent.parent / "manifest.json"
        if not path.is_file() or not manifest.is_file():
            return None
        entries = {e["path"]: e["samples"] for e in json.loads(manifest.read_text()).get("shards", [])}
        rel = f"{path.parent.name}/{path.name}"
        if rel not in entries:
            return None
        total += entries[rel]
    return total


# --- stages ------------------------------------------------------------------------------------

def shard_stream(urls: Sequence[str], rng: random.Random, shuffle: bool, start: int = 0, step: int = 1) -> Iterator[str]:
    """Endless shard URLs: drawn with replacement when shuffling; else every ``step``-th shard
    from ``start`` (one reader of ``step``: readers share out the shards, none twice)."""
    i = start
    while True:
        if shuffle:
            yield urls[rng.randrange(len(urls))]
        else:
            yield urls[i % len(urls)]
            i += step


def read_samples(urls: Iterable[str]) -> Iterator[dict]:
    """Samples (key, url, field -> bytes) of each shard, read whole and split by a lean tar
    parser (tarfile's costs as much as decoding at 128 px). A damaged shard is reported and
    left after its last good sample."""
    for url in urls:
        try:
            with wds.gopen(url) as stream:
                buf = stream.read()
        except OSError as e:
            raise DatasetError(f"{url}: cannot read shard ({e})") from None
        sample: dict = {}
        try:
            for m in iter_members_in(buf, url):
                key, field = split_member_name(m.name)
                if sample and sample["__key__"] != key:
                    yield sample
                    sample = {}
                if not sample:
                    sample = {"__key__": key, "__url__": url}
                sample[field] = buf[m.offset:m.offset + m.size]
        except TarFormatError as e:
            warnings.warn(f"{e}; skipping the rest of the shard", stacklevel=2)
            continue
        if sample:
            yield sample


def decode_image(data: bytes) -> np.ndarray:
    """Encoded RGB to (H, W, 3) uint8: JPEG with simplejpeg (the fastest decoder measured here),
    anything else with OpenCV."""
    if data[:2] == b"\xff\xd8":
        return simplejpeg.decode_jpeg(data, colorspace="RGB")
    return decode_rgb(data)


_MEMBER_NAMES = {name: (f"{name}.jpg", f"{name}.png", name)
                 for name in (*IMAGE_FIELDS, "json", *MAP_FIELDS["depth"], *MAP_FIELDS["inst"])}


def _field(sample: dict, name: str, required: bool) -> bytes | None:
    for key in _MEMBER_NAMES[name]:
        if key in sample:
            return sample[key]
    if required:
        raise DatasetError(f"{sample['__url__']}: sample {sample['__key__']} lacks its {name} field")
    return None


def decode_pair(sample: dict, maps: Sequence[str] = ("depth", "inst")) -> dict:
    """One encoded pair sample to arrays, as decoded (raises CorruptSample on undecodable
    bytes): src, tgt (H, W, 3) uint8; K_src, K_tgt (3, 3) and src_cam2world, tgt_cam2world
    (4, 4) float32; and for each of ``maps`` the sample holds, src_depth, tgt_depth, src_inst,
    tgt_inst (H, W) uint16 (converted to the batch's types out of a slab, see slabs.py)."""
    raw = {name: _field(sample, name, required=True) for name in (*IMAGE_FIELDS, "json")}
    try:
        record = orjson.loads(raw["json"])
        out = {"__key__": sample["__key__"], "__url__": sample["__url__"]}
        for name in IMAGE_FIELDS:
            out[name] = decode_image(raw[name])
        for m in maps:
            for name in MAP_FIELDS[m]:
                data = _field(sample, name, required=False)
                if data is not None:
                    out[name] = decode_png16(data)
        for side in IMAGE_FIELDS:
            out[f"K_{side}"] = np.array(record[f"K_{side}"], np.float32)
            out[f"{side}_cam2world"] = np.array(record[f"{side}_cam2world"], np.float32)
    except (ValueError, KeyError, TypeError, RuntimeError) as e:  # simplejpeg raises ValueError
        raise CorruptSample(f"{sample['__url__']}: sample {sample['__key__']}: {e}") from None
    return out


def decode_pairs(samples: Iterable[dict], maps: Sequence[str], skipped: list[int], threads: int = 1) -> Iterator[dict]:
    """decode_pair over a stream, in order, on ``threads`` threads (both decoders release the
    GIL); corrupt samples are skipped, counted in ``skipped[0]`` and reported with a warning
    naming the sample and its shard."""

    def deliver(job):
        try:
            return job.result() if isinstance(job, Future) else decode_pair(job, maps)
        except CorruptSample as e:
            skipped[0] += 1
            warnings.warn(f"skipping corrupt sample: {e}", stacklevel=3)
            return None

    if threads <= 1:
        for sample in samples:
            pair = deliver(sample)
            if pair is not None:
                yield pair
        return
    with ThreadPoolExecutor(threads) as pool:
        pending: deque = deque()
        for sample in samples:
            pending.append(pool.submit(decode_pair, sample, maps))
            while len(pending) >= 2 * threads:
                pair = deliver(pending.popleft())
                if pair is not None:
                    yield pair
        while pending:
            pair = deliver(pending.popleft())
            if pair is not None:
                yield pair


def sample_rays(pairs: Iterable[dict], n_rays: int, rng: np.random.Generator) -> Iterator[dict]:
    """Add ``n_rays`` target rays per pair, pixels drawn without replacement: rays_o, rays_d
    (R, 3) (origins, unit directions, world), rays_rgb (R, 3) in [0, 1], rays_uv (R, 2) pixel
    indices (column, row), and rays_depth (R,) z-depth in metres when the target has depth."""
    for pair in pairs:
        h, w, _ = pair["tgt"].shape
        flat = rng.choice(h * w, size=min(n_rays, h * w), replace=False)
        v, u = np.divmod(flat, w)
        origins, dirs = pixel_rays(pair["K_tgt"].astype(np.float64), pair["tgt_cam2world"].astype(np.float64), u, v)
        pair["rays_o"], pair["rays_d"] = origins.astype(np.float32), dirs.astype(np.float32)
        pair["rays_rgb"] = pair["tgt"][v, u].astype(np.float32) / 255.0
        pair["rays_uv"] = np.stack([u, v], -1).astype(np.int64)
        if "tgt_depth" in pair:
            pair["rays_depth"] = pair["tgt_depth"][v, u].astype(np.float32) * DEPTH_SCALE
        yield pair


def batch_into_slabs(pairs: Iterable[dict], batch_size: int, ring: SlabRing) -> Iterator[dict]:
    """Batches of ``batch_size`` decoded pairs, each pair copied into its row of a slab of
    ``ring`` as it comes, while its arrays are still in the CPU's cache (copying whole batches
    at the end cost ~4x more: they no longer fit). Yields keys, URLs and the slab's slot."""
    keys: list[str] = []
    urls: list[str] = []
    for pair in pairs:
        if not keys:
            slot, slab = ring.acquire(pair, batch_size)
        store_row(pair, slab, len(keys), keys[0] if keys else pair["__key__"])
        keys.append(pair["__key__"])
        urls.append(pair["__url__"])
        if len(keys) == batch_size:
            yield {"__key__": keys, "__url__": urls, "__slot__": slot}
            keys, urls = [], []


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
    """pairs per epoch, all ranks together"""
    shuffle: bool = True
    """resample shards and shuffle samples; False: each (rank, worker) reads every
    (world x workers)-th shard in order, so each pair comes once when shards divide evenly"""
    seed: int = 0
    shuffle_buffer: int = 1000
    """encoded samples held for shuffling (128 px pairs: ~15 kB each)"""
    rays: int | None = None
    """target rays sampled per pair in the workers; None: none"""
    maps: tuple[str, ...] = ("depth", "inst")
    """per-pixel maps to decode when the shards hold them"""
    compact: bool = False
    """deliver images as uint8 and maps as uint16 (convert on the device with expand_compact)"""
    decode_threads: int = 1
    """threads decoding in each worker, or in the main process without workers"""
    pin_memory: bool = False
    """deliver batches in page-locked memory (when CUDA is available), for fast copies to a GPU"""

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size}")
        if self.epoch_pairs < 1:
            raise ValueError(f"epoch_pairs must be at least 1, got {self.epoch_pairs}")
        if self.decode_threads < 1:
            raise ValueError(f"decode_threads must be at least 1, got {self.decode_threads}")
        if self.rays is not None and self.rays < 1:
            raise ValueError(f"rays must be at least 1, got {self.rays}")
        unknown = set(self.maps) - set(MAP_FIELDS)
        if unknown:
            raise ValueError(f"unknown maps {sorted(unknown)} (choose from {', '.join(MAP_FIELDS)})")


class PairStream(torch.utils.data.IterableDataset):
    """Batches of one epoch for this rank, split exactly between the DataLoader's workers."""

    def __init__(self, urls: list[str], cfg: LoaderConfig):
        self.urls, self.cfg, self.epoch = list(urls), cfg, 0
        # Set in the main process before workers start: they do not see its process group.
        self.rank_world: tuple[int, int] | None = None
        # Per worker, a semaphore counting its free slabs (set by PairLoader).
        self.free_slabs: list | None = None
        self.slabs_per_worker = 1

    def batches_per_rank(self, world: int) -> int:
        return max(1, self.cfg.epoch_pairs // (world * self.cfg.batch_size))

    def __iter__(self):
        cfg = self.cfg
        rank, world = self.rank_world or rank_and_world()
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        total = self.batches_per_rank(world)
        mine = total // workers + (worker < total % workers)
        if mine == 0:
            return
        seed = [cfg.seed, self.epoch, rank, worker]
        rng = random.Random(str(seed))
        readers = world * workers
        stream = read_samples(shard_stream(self.urls, rng, cfg.shuffle, start=rank * workers + worker, step=readers))
        if cfg.shuffle:
            # No more buffered than this worker will deliver a few times over (short epochs).
            size = min(cfg.shuffle_buffer, 4 * mine * cfg.batch_size)
            stream = wds.shuffle(size, initial=size, rng=rng)(stream)
        skipped = [0]
        pairs = decode_pairs(stream, cfg.maps, skipped, cfg.decode_threads)
        if cfg.rays:
            pairs = sample_rays(pairs, cfg.rays, np.random.default_rng(seed))
        if info is None:  # one slab, converted before the next batch fills it
            ring = SlabRing(1)
            pin = cfg.pin_memory and torch.cuda.is_available()
        elif self.free_slabs is None:
            raise RuntimeError("a PairStream with DataLoader workers needs PairLoader (make_loader), which hands slabs back")
        else:
            ring = SlabRing(self.slabs_per_worker, shared=True, free=self.free_slabs[worker])
        reported = 0
        # islice: a batch past this worker's share is never decoded (nor holds a slab).
        for batch in itertools.islice(batch_into_slabs(pairs, cfg.batch_size, ring), mine):
            slot = batch.pop("__slot__")
            if info is None:
                batch.update(convert_slab(ring.arrays[slot], cfg.compact, pin))
            else:  # converted by the main process (SlabReader)
                batch.update(__worker__=worker, __slot__=slot, __slab__=ring.hand_over(slot))
            batch["__skipped__"] = skipped[0] - reported  # corrupt samples since the last batch
            reported = skipped[0]
            yield batch


def as_is(batch: dict) -> dict:
    return batch


class PairLoader:
    """A torch DataLoader over a PairStream with a fixed number of batches per epoch.

    ``len(loader)`` is the batches per epoch on this rank; ``set_epoch(e)`` reseeds the
    shuffles; ``skipped`` counts the corrupt samples skipped so far. With workers, batches come
    through reusable shared slabs (see SlabRing) and are converted here."""

    def __init__(self, stream: PairStream, num_workers: int, prefetch_factor: int = 2):
        self.stream, self.num_workers = stream, num_workers
        self.skipped = 0
        # A worker fills one slab while the main process converts another and
        # prefetch_factor - 1 wait in the queue: one more slab than that, and it never waits.
        stream.slabs_per_worker = prefetch_factor + 1
        kwargs = {"prefetch_factor": prefetch_factor} if num_workers > 0 else {}
        # Batches are made whole by the stream: the default conversion pass would only cost time.
        self.loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=num_workers,
                                                  collate_fn=as_is, **kwargs)

    def set_epoch(self, epoch: int) -> None:
        self.stream.epoch = epoch

    def __len__(self) -> int:
        return self.stream.batches_per_rank(rank_and_world()[1])

    def __iter__(self):
        stream, cfg = self.stream, self.stream.cfg
        stream.rank_world = rank_and_world()
        free = [torch.multiprocessing.Semaphore(stream.slabs_per_worker) for _ in range(self.num_workers)]
        stream.free_slabs = free
        reader = SlabReader(free, cfg.compact, cfg.pin_memory and torch.cuda.is_available())
        try:
            for batch in self.loader:
                self.skipped += int(batch.pop("__skipped__"))
                yield reader.read(batch) if "__slot__" in batch else batch
        finally:  # wake workers waiting for a slab, so that they see the loader shut down
            for sem in free:
                for _ in range(stream.slabs_per_worker):
                    sem.release()


def make_loader(shards, batch_size: int, num_workers: int = 2, shuffle: bool = True, seed: int = 0,
                split: str = "train", rays: int | None = None, epoch_pairs: int | None = None,
                shuffle_buffer: int = 1000, maps: Sequence[str] = ("depth", "inst"),
                compact: bool = False, decode_threads: int = 1, pin_memory: bool = False) -> PairLoader:
    """A loader of pair batches from ``shards`` (see ``resolve_shards``).

    Batches are dicts: src, tgt (B, 3, H, W) float32 in [0, 1]; K_src, K_tgt (B, 3, 3);
    src_cam2world, tgt_cam2world (B, 4, 4); __key__ and __url__ (lists); when the shards hold
    them, src_depth, tgt_depth (B, H, W) metres and src_inst, tgt_inst (B, H, W) int64; with
    ``rays``, rays_o, rays_d, rays_rgb (B, R, 3), rays_uv (B, R, 2), rays_depth (B, R).
    ``compact=True`` delivers src, tgt as uint8 and depth (millimetres) and ids as uint16, a
    quarter of the bytes to pass between processes and to a GPU; ``expand_compact(batch)``
    converts on the device. ``decode_threads`` > 1 decode in parallel threads (in each worker,
    or in the main process without workers; at 128 px measured no faster than one).
    ``epoch_pairs`` defaults to the pairs the shards hold (from their manifest); remote shards
    need it given. ``pin_memory`` allocates batches page-locked (when CUDA is available)."""
    urls, count = resolve_shards(shards, split)
    if epoch_pairs is None:
        if count is None:
            raise ValueError("epoch_pairs is needed: the shards' pair count is not known from a manifest")
        epoch_pairs = count
    if num_workers < 0:
        raise ValueError(f"num_workers must be at least 0, got {num_workers}")
    cfg = LoaderConfig(batch_size=batch_size, epoch_pairs=epoch_pairs, shuffle=shuffle, seed=seed,
                       shuffle_buffer=shuffle_buffer, rays=rays, maps=tuple(maps), compact=compact,
                       decode_threads=decode_threads, pin_memory=pin_memory)
    return PairLoader(PairStream(urls, cfg), num_workers=num_workers)


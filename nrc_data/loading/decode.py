"""Decoding pair samples: encoded members straight into the rows of a batch's slab, rays sampled.

A corrupt sample (bytes that do not decode, a member missing or held twice, cameras the
contract cannot mean) raises ``CorruptSample`` (skipped and counted by ``decode_into_slabs``); a
pair whose images are of another size than its batch's raises ``MixedSizes``.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Callable, Iterable, Iterator, Sequence

import numpy as np
import orjson

from nrc_data.contract.codecs import ImageShapeError
from nrc_data.contract.fields import (
    DEFAULT_MAPS,
    DEPTH_SCALE,
    FIELDS,
    PAIR_CAMERAS,
    PAIR_FIELDS,
    PAIR_IMAGES,
    PAIR_MAPS,
    RECORD,
    RGB,
    SIDES,
)
from nrc_data.geometry.camera import check_pinhole, pixel_rays
from nrc_data.run.errors import DatasetError
from nrc_data.sources.formats.checks import MAX_COORDINATE, MAX_FOCAL

from .slabs import SlabRing, mixed_sizes_error, store_row
from .stages import MEMBER_NAMES, NothingDecodes

if TYPE_CHECKING:
    from .stream import LoaderConfig


class CorruptSample(ValueError):
    """A sample whose bytes do not decode: skipped and counted, never delivered."""


class MixedSizes(Exception):
    """A pair whose field ``name`` (``found``: shape and dtype) does not fit its batch's slab."""

    def __init__(self, name: str, found: str):
        super().__init__(name, found)
        self.name, self.found = name, found


DECODED_FIELDS = (*PAIR_FIELDS, *PAIR_CAMERAS)  # by decode_pair


def _field(sample: dict, name: str, required: bool) -> bytes | None:
    for key in MEMBER_NAMES[name]:
        if key in sample:
            return sample[key]
    if required:
        raise CorruptSample(f"{sample['__url__']}: sample {sample['__key__']} lacks its {name} field")
    return None


def decode_pair(sample: dict, maps: Sequence[str] = DEFAULT_MAPS, out: dict[str, np.ndarray] | None = None) -> dict:
    """One encoded pair sample to arrays, each field by its codec (raises CorruptSample on
    undecodable bytes, a member missing or held twice, or cameras the contract cannot mean: see
    check_cameras): src, tgt (H, W, 3) uint8; K_src, K_tgt (3, 3) and src_cam2world,
    tgt_cam2world (4, 4) float32; and for each of ``maps`` the sample holds, its two sides'
    stored values (src_depth, tgt_depth, src_inst, tgt_inst (H, W) uint16; a map of C channels
    (H, W, C)), converted to the batch's types out of a slab (see slabs.py).

    With ``out`` (field -> array, a slab's row), the fields it names are decoded straight into
    its arrays (MixedSizes if an image or map has another shape)."""
    if "__corrupt__" in sample:  # found so in reading (see read_samples)
        raise CorruptSample(f"{sample['__url__']}: sample {sample['__key__']}: {sample['__corrupt__']}")
    images = [_field(sample, name, required=True) for name in PAIR_IMAGES]
    text = _field(sample, RECORD, required=True)
    out = out or {}
    pair = {"__key__": sample["__key__"], "__url__": sample["__url__"]}
    name = ""
    try:
        record = orjson.loads(text)
        for name, data in zip(PAIR_IMAGES, images):
            pair[name] = RGB.codec.decode(data, out.get(name))
        for m in maps:
            decode = FIELDS[m].codec.decode
            for name in PAIR_MAPS[m]:
                data = _field(sample, name, required=False)
                if data is not None:
                    pair[name] = decode(data, out.get(name))
        check_cameras(record, pair)
        for name in PAIR_CAMERAS:
            pair[name] = value = np.array(record[name], np.float32)  # within float32's range: checked
            if name in out:
                out[name][...] = value
    except ImageShapeError as e:
        raise MixedSizes(name, f"{e.shape} {out[name].dtype}") from None
    except (ValueError, KeyError, TypeError, RuntimeError) as e:  # simplejpeg raises ValueError
        raise CorruptSample(f"{sample['__url__']}: sample {sample['__key__']}: {e}") from None
    return pair


# How far a pose's rotation may be off orthonormal (see _pose_problem), and its last row off
# [0, 0, 0, 1]: lenient, for only what the contract cannot mean is refused. Stored poses are off
# by ~1e-16 (ingest repairs any past 1e-12), rounded to float32 by ~3e-8; shard and verify hold
# frames to 1e-4.
POSE_TOLERANCE = 1e-3
_CAMERAS = tuple((side, f"K_{side}", f"{side}_cam2world") for side in SIDES)  # each side's image, K, pose


def check_cameras(record: dict, pair: dict) -> None:
    """ValueError naming the first camera of a pair record that the contract cannot mean, and
    what is wrong with it; ``pair`` holds the decoded images (H, W, 3), which bound the
    principal points. On the parsed numbers (plain floats: on 3x3 and 4x4 matrices numpy's
    per-call overhead made the checks several times slower)."""
    for side, intrinsics, pose in _CAMERAS:
        height, width = pair[side].shape[:2]
        for name in (intrinsics, pose):
            try:
                if name == intrinsics:
                    problem = _pinhole_problem(record[name], width, height)
                else:
                    problem = _pose_problem(record[name])
            except (TypeError, ValueError):  # not rows of numbers, or not as many
                problem = "not a {}x{} matrix of numbers".format(*PAIR_CAMERAS[name])
            if problem:
                raise ValueError(f"{name}: {problem}")


def _pinhole_problem(K: list, width: int, height: int) -> str | None:
    """What keeps ``K`` (3 rows of 3 numbers) from being the contract's intrinsics of a
    ``width`` x ``height`` image, or None: pinhole, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (as
    check_pinhole accepts it), in the importers' ranges: fx and fy in (0, MAX_FOCAL], the
    principal point within the image widened by its own size on each side."""
    (fx, skew, cx), (zero, fy, cy), (l0, l1, l2) = K
    if not (0 < fx <= MAX_FOCAL and 0 < fy <= MAX_FOCAL):
        return f"focal lengths {fx:g}, {fy:g} not in (0, {MAX_FOCAL:g}]"
    if not (skew == zero == l0 == l1 == 0 and l2 == 1):  # not as nrc writes it: check_pinhole decides (rare)
        try:
            check_pinhole(K)
        except ValueError as e:
            return str(e)
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        return (f"principal point ({cx:g}, {cy:g}) outside [{-width}, {2 * width}] x [{-height}, {2 * height}] "
                f"(its image is {width} x {height})")
    return None


def _pose_problem(pose: list) -> str | None:
    """What keeps ``pose`` (4 rows of 4 numbers) from being a contract cam2world, or None: its
    last row [0, 0, 0, 1], its rotation orthonormal with determinant +1 (columns x and y of unit
    length and orthogonal, z their cross product, each within POSE_TOLERANCE), its centre within
    the importers' MAX_COORDINATE of the origin (so that every entry fits float32)."""
    (a, b, c, x), (d, e, f, y), (g, h, i, z), (l0, l1, l2, l3) = pose
    tol = POSE_TOLERANCE
    if not (-tol <= l0 <= tol and -tol <= l1 <= tol and -tol <= l2 <= tol and -tol <= l3 - 1 <= tol):
        return f"last row {pose[3]}, not [0, 0, 0, 1]"
    if not (-tol <= a * a + d * d + g * g - 1 <= tol and -tol <= b * b + e * e + h * h - 1 <= tol
            and -tol <= a * b + d * e + g * h <= tol and -tol <= d * h - g * e - c <= tol
            and -tol <= g * b - a * h - f <= tol and -tol <= a * e - d * b - i <= tol):
        with np.errstate(all="ignore"):  # wild entries: inf, shown as such
            R = np.array(pose, np.float64)[:3, :3]
            return (f"rotation not orthonormal with determinant +1 (R^T R differs from identity by "
                    f"{np.abs(R.T @ R - np.eye(3)).max():.2g}, determinant {np.linalg.det(R):.3g})")
    if not (-MAX_COORDINATE <= x <= MAX_COORDINATE and -MAX_COORDINATE <= y <= MAX_COORDINATE
            and -MAX_COORDINATE <= z <= MAX_COORDINATE):
        return f"camera centre ({x:g}, {y:g}, {z:g}) farther than {MAX_COORDINATE:g} from the origin"
    return None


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


class BatchEnd:
    """A mark in a stream of samples: the ``pairs`` samples of batch ``batch`` (a global batch
    number) end here; the batch comes short if some of them were corrupt."""

    def __init__(self, batch: int, pairs: int):
        self.batch, self.pairs = batch, pairs


def decode_into_slabs(samples: Iterable[dict | BatchEnd], cfg: LoaderConfig, ring: SlabRing, skipped: list[int],
                      rays_rng: Callable[[dict], np.random.Generator],
                      watch: NothingDecodes | None = None) -> Iterator[dict]:
    """Batches of ``cfg.batch_size`` pairs, each decoded straight into its row of a slab of
    ``ring`` (copying decoded pairs into the slab cost ~10% of the loader's time at 128 px);
    the batch's first pair, decoded on its own, sets the slab's layout. With ``cfg.rays``, rays
    are sampled from each pair with the generator ``rays_rng(sample)``. Corrupt samples are
    skipped, counted in ``skipped[0]`` and reported with a warning naming the sample and its
    shard (and told ``watch``, as are the pairs that decode); the strays riding on a sample
    (see read_samples) are counted and reported too, not told ``watch`` (they are no pair
    samples of the shard). Yields keys, URLs and the slot; a ``BatchEnd`` in ``samples`` ends a
    batch there (DatasetError if none of its pairs decodes: every rank must yield its
    batches), and a finite ``samples`` ends with a short batch (its slab's first rows) if need
    be."""
    keys: list[str] = []
    urls: list[str] = []
    slot, slab, in_place, copied = 0, {}, [], []  # set by each batch's first pair
    since_end = 0  # pairs decoded since the last BatchEnd
    for sample in samples:
        if isinstance(sample, BatchEnd):
            if not since_end:
                raise DatasetError(f"global batch {sample.batch}: none of its {sample.pairs} pair(s) decodes (each "
                                   "skipped, see the warnings)")
            if keys:  # a batch made short by corrupt samples
                yield {"__key__": keys, "__url__": urls, "__slot__": slot}
            keys, urls, since_end = [], [], 0
            continue
        for stray in sample.get("__strays__", ()):  # samples of the shard holding no pair member
            skipped[0] += 1
            warnings.warn(f"skipping a sample that holds no pair member: {stray}", stacklevel=2)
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
            add_rays(pair, cfg.rays, rays_rng(sample))
        if not row:
            slot, slab = ring.acquire(pair, cfg.batch_size)
            in_place = [name for name in DECODED_FIELDS if name in slab]
            copied = [name for name in slab if name not in in_place]  # rays
        store_row(pair, slab, row, keys[0] if keys else pair["__key__"], copied if row else slab)
        keys.append(pair["__key__"])
        urls.append(pair["__url__"])
        since_end += 1
        if len(keys) == cfg.batch_size:
            yield {"__key__": keys, "__url__": urls, "__slot__": slot}
            keys, urls = [], []
    if keys:
        yield {"__key__": keys, "__url__": urls, "__slot__": slot}

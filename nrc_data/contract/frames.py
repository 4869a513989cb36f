"""The frame store: a frame dataset directory of the contract, written and read.

```
DATA/manifest.json              kind "frames": generator, counts, shards with sha256
DATA/frames.parquet             one row per frame, with each field's offset inside its tar
DATA/frames/frames-000007.tar   one shard per scene, the samples of each video in order
DATA/parts/frames/frames-000007.parquet  the shard's index rows and checksum (for resume and merge)
DATA/parts/generator.json       the configuration every shard of DATA was made with
```

Shards and parts are written by ``store.ShardStore`` (part first, both atomically), so a run
killed at any moment leaves complete shards or none. ``finalize`` derives frames.parquet and the manifest from
the parts, so they depend only on which shards exist, never on how or where they were made.
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import sha256_file, write_json_atomic

from . import schemas
from .store import ShardStore

DEPTH_SCALE = 0.001  # metres per unit of depth.png (millimetres)
FIELDS = ("rgb", "depth", "inst", "json")


def frame_key(scene: int, video: int, t: int) -> str:
    return f"s{scene:06d}_v{video:02d}_t{t:04d}"


def shard_name(scene: int) -> str:
    return f"frames-{scene:06d}"


@dataclass
class Frame:
    """One rendered or imported frame.

    rgb (H, W, 3) uint8 RGB; depth (H, W) float32 z-depth in metres, 0 = invalid, or None;
    inst (H, W) uint16 instance ids, 0 = void, or None; record: the frame's json field.
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    inst: np.ndarray | None
    record: dict


# --- encoding -------------------------------------------------------------------------------

def encode_rgb_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")  # what a figure (preview, codebook) is written as, by its name


def check_image_name(path: Path) -> Path:
    """``path`` as a Path; ValueError naming ``--out`` unless its extension is an image's."""
    path = Path(path)
    if path.suffix.lower() not in IMAGE_EXTENSIONS:
        raise ValueError(f"--out {path}: must end in {', '.join(IMAGE_EXTENSIONS)} "
                         "(the image is encoded by its extension)")
    return path


def encode_image_as(path: Path, rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB encoded as ``path``'s extension says (PNG or JPEG)."""
    suffix = check_image_name(path).suffix.lower()
    ok, buf = cv2.imencode(suffix, np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"{suffix} encoding failed")
    return buf.tobytes()


# Rows left unfiltered: on depth and instance maps libpng's adaptive filters (Paeth mostly)
# made files no smaller (depth 1787 vs 1494 bytes at 128 px, ids 834 vs 862) and decoding
# 1.5-1.8x slower (the loader's largest cost), encoding 2.7x slower. OpenCV < 4.11 lacks the flag.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1] + (
    [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE] if hasattr(cv2, "IMWRITE_PNG_FILTER") else [])


def encode_png16(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image.astype(np.uint16, copy=False), _PNG_PARAMS)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def depth_to_png16(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres to (H, W) uint16 millimetres; beyond 65.535 m counts as invalid (0)."""
    with np.errstate(over="ignore"):  # past float32's range: inf, invalid like any other far value
        mm = np.rint(depth_m / DEPTH_SCALE)
    mm[(mm > 65535) | ~np.isfinite(mm) | (mm < 0)] = 0
    return mm.astype(np.uint16)


def depth_range_loss(depth_m: np.ndarray) -> tuple[int, int]:
    """(valid, lost) of a (H, W) metres map: its depths > 0 (inf included, NaN not), and how
    many of those ``depth_to_png16`` stores as 0 = no depth (past 65.535 m, or under 0.5 mm)."""
    valid = depth_m > 0
    return int(valid.sum()), int((valid & (depth_to_png16(depth_m) == 0)).sum())


def decode_rgb(data: bytes) -> np.ndarray:
    """Encoded JPEG or PNG bytes to (H, W, 3) uint8 RGB."""
    img = _cv2_decode(data, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable image")
    return img[..., ::-1]


def _cv2_decode(data: bytes, flags: int) -> np.ndarray | None:
    """cv2.imdecode, its errors (an empty buffer, a size it cannot allocate) as ValueError."""
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as e:
        raise ValueError(f"image does not decode ({str(e).strip().splitlines()[-1]})") from None


def decode_png16(data: bytes, out: np.ndarray | None = None) -> np.ndarray:
    """16-bit PNG bytes to (H, W) uint16, without the 8-bit conversion of generic decoders;
    into ``out`` (H, W) uint16 when given (ValueError if its shape differs).

    The PNGs this project writes (grey, 16 bits, rows unfiltered) are inflated with zlib and
    byte-swapped by numpy straight into the output: 1.3x faster than OpenCV, whose libpng swaps
    in a pass of its own (the loader's largest cost after JPEG). Others go to OpenCV."""
    img = _decode_unfiltered_png16(data, out)
    if img is None:
        img = _cv2_decode(data, cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.ndim != 2:
            raise ValueError("not a single-channel 16-bit PNG")
        return into_buffer(img, out)
    return img


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_GREY16 = bytes([16, 0, 0, 0, 0])  # bit depth, colour type grey, deflate, adaptive filters, no interlace


def _decode_unfiltered_png16(data: bytes, out: np.ndarray | None) -> np.ndarray | None:
    """The fast path of ``decode_png16``; None for a PNG it does not cover (OpenCV's then).
    Checks every chunk's CRC and zlib's Adler-32, as libpng does: a damaged file is a
    ValueError, never an image."""
    if data[:8] != _PNG_SIGNATURE or data[8:16] != b"\0\0\0\x0dIHDR" or data[24:29] != _GREY16:
        return None
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if not (0 < width < 2**31 and 0 < height < 2**31):
        raise ValueError(f"PNG of {width} x {height} pixels")
    pos, idat, after_idat = 8, [], False
    while True:
        if pos + 12 > len(data):
            raise ValueError("truncated PNG")
        size = int.from_bytes(data[pos:pos + 4], "big")
        end = pos + 8 + size
        kind = data[pos + 4:end]
        if zlib.crc32(kind) != int.from_bytes(data[end:end + 4], "big"):
            raise ValueError(f"PNG chunk {data[pos + 4:pos + 8]!r}: CRC mismatch")
        if kind[:4] == b"IDAT":
            if after_idat:  # IDAT chunks must be consecutive
                return None
            idat.append(kind[4:])
        elif kind[:4] == b"IEND":
            break
        elif pos > 8 and kind[0] < 97:  # a critical chunk other than IHDR, IDAT, IEND (PLTE)
            return None
        else:
            after_idat = bool(idat)
        pos = end + 4
    row = 1 + 2 * width  # a filter-type byte, then big-endian samples
    stream = idat[0] if len(idat) == 1 else b"".join(idat)
    inflate = zlib.decompressobj()
    try:  # never more than the header's size (+1, to tell more): a small file can inflate to GBs
        raw = inflate.decompress(stream, height * row + 1)
    except zlib.error as e:
        raise ValueError(f"PNG image data: {e}") from None
    if len(raw) != height * row or not inflate.eof:  # eof: complete, its Adler-32 checked
        raise ValueError("PNG image data of the wrong size")
    if raw[::row].count(0) != height:  # filtered rows (written elsewhere): OpenCV undoes the filters
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(height, row)
    if out is None:
        out = np.empty((height, width), np.uint16)
    else:
        check_shape((height, width), out)
    out[...] = rows[:, 1:].view(">u2")
    return out


def check_shape(shape: tuple, out: np.ndarray) -> None:
    """ImageShapeError unless an image of ``shape`` fits the buffer ``out``."""
    if tuple(shape) != out.shape:
        raise ImageShapeError(shape, out.shape)


def into_buffer(img: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """A decoded image copied into ``out`` when given (ImageShapeError if it does not fit)."""
    if out is None:
        return img
    check_shape(img.shape, out)
    out[...] = img
    return out


class ImageShapeError(ValueError):
    """An image of another shape than the buffer it is decoded into."""

    def __init__(self, shape: tuple, expected: tuple):
        super().__init__(f"image of shape {tuple(shape)}, expected {tuple(expected)}")
        self.shape = tuple(shape)


def dumps_record(record: dict) -> bytes:
    return dumps_json_value(record)


def camera_json(raw: bytes) -> tuple[bytes, bytes]:
    """The JSON text of a frame record's ``K`` and ``cam2world``, cut out of the record
    without parsing it: the sharder's hot path, where parsing every frame's record (its floats
    and its instances) and formatting the floats again cost ~15% of writing pairs. Records our
    writer did not lay out (no single ``"K":[[`` ... ``]]``) are parsed. ValueError for
    non-finite values (which strict JSON readers, the loader's included, refuse)."""
    fragments = []
    for marker in (b'"K":[[', b'"cam2world":[['):
        start = raw.find(marker)
        end = raw.find(b"]]", start)
        if start < 0 or end < 0 or raw.find(marker, start + 1) >= 0:
            record = json.loads(raw)
            fragments = [dumps_json_value(record["K"]), dumps_json_value(record["cam2world"])]
            break
        fragments.append(raw[start + len(marker) - 2:end + 2])
    if any(b"N" in f or b"I" in f for f in fragments):  # NaN, Infinity: json.dumps writes them so
        raise ValueError("K or cam2world holds a non-finite value")
    return fragments[0], fragments[1]


def dumps_json_value(value) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


def encode_frame(frame: Frame, jpeg_quality: int = 90) -> list[tuple[str, bytes]]:
    """The tar fields of one frame sample, in their order in the shard."""
    fields = [("rgb.jpg", encode_rgb_jpeg(frame.rgb, jpeg_quality))]
    if frame.depth is not None:
        fields.append(("depth.png", encode_png16(depth_to_png16(frame.depth))))
    if frame.inst is not None:
        fields.append(("inst.png", encode_png16(frame.inst)))
    fields.append(("json", dumps_record(frame.record)))
    return fields


def index_row(record: dict, shard: str, offsets: dict[str, tuple[int, int]]) -> dict:
    """One frames.parquet row; ``offsets`` maps a field name ("rgb.jpg", ...) to (offset, size)."""
    K = record["K"]
    rgb_name = next(name for name in offsets if name.startswith("rgb."))
    row = {
        "key": frame_key(record["scene"], record["video"], record["t"]),
        "scene": record["scene"],
        "video": record["video"],
        "t": record["t"],
        "action": record["action"],
        "width": record["width"],
        "height": record["height"],
        "fx": K[0][0],
        "fy": K[1][1],
        "cx": K[0][2],
        "cy": K[1][2],
        "cam2world": [v for r in record["cam2world"] for v in r],
        "shard": shard,
        "rgb_name": rgb_name,
    }
    for field, name in (("rgb", rgb_name), ("depth", "depth.png"), ("inst", "inst.png"), ("json", "json")):
        offset, size = offsets.get(name, (None, None))
        row[f"{field}_offset"], row[f"{field}_size"] = offset, size
    return row


def rows_to_table(rows: list[dict]) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=schemas.index_schema("frames"))


# --- reading ----------------------------------------------------------------------------------

class FrameReader:
    """Reads fields of indexed frames by offset, one ``pread`` each, keeping shards open."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._fds: dict[str, int] = {}

    def read(self, row: dict, field: str) -> bytes:
        """The bytes of one field ("rgb", "depth", "inst", "json") of an index row."""
        offset, size = row[f"{field}_offset"], row[f"{field}_size"]
        if offset is None:
            raise KeyError(f"frame {row['key']} has no {field} field")
        return self.read_span(row["shard"], offset, size)

    def read_span(self, shard: str, offset: int, size: int) -> bytes:
        """``size`` bytes at ``offset`` of the shard at relative path ``shard``."""
        fd = self._fds.get(shard)
        if fd is None:
            fd = self._fds[shard] = os.open(self.root / shard, os.O_RDONLY)
        data = os.pread(fd, size, offset)
        if len(data) != size:
            raise DatasetError(f"{self.root / shard}: truncated reading {size} bytes at {offset}")
        return data

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_field(root: Path, row: dict, field: str) -> bytes:
    """One field of one indexed frame (opens and closes its shard; use FrameReader for many)."""
    with FrameReader(root) as reader:
        return reader.read(row, field)


def load_manifest(root: Path, kind: str | None = None) -> dict:
    """Read and validate ``root/manifest.json``; DatasetError with a one-line reason otherwise."""
    root = Path(root)
    path = root / "manifest.json"
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset directory")
    if not path.is_file():
        raise DatasetError(f"{path}: missing: {root} is not an nrc dataset (or its run has not finished)")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None
    schemas.validate(manifest, "manifest", where=str(path))
    if kind is not None and manifest["kind"] != kind:
        raise DatasetError(f"{path}: a {manifest['kind']} dataset, expected a {kind} dataset")
    return manifest


def load_index(root: Path, manifest: dict) -> pa.Table:
    """The dataset's Parquet index, checked against the manifest's sha256 and the contract's
    schema; DatasetError naming the file otherwise."""
    path = Path(root) / manifest["index"]["path"]
    if not path.is_file():
        raise DatasetError(f"{path}: missing (listed in {Path(root) / 'manifest.json'})")
    if sha256_file(path) != manifest["index"]["sha256"]:
        raise DatasetError(f"{path}: sha256 differs from the manifest's; run nrc-data verify {root}")
    table = pq.read_table(path)
    schemas.check_index_schema(table.schema, manifest["kind"], str(path))
    return table


def scene_ranges(scenes: Iterable[int]) -> list[list[int]]:
    """Sorted scene ids as disjoint half-open [start, stop) ranges."""
    ranges: list[list[int]] = []
    for s in sorted(set(scenes)):
        if ranges and ranges[-1][1] == s:
            ranges[-1][1] = s + 1
        else:
            ranges.append([s, s + 1])
    return ranges


# --- writing ----------------------------------------------------------------------------------

class FrameStore:
    """A frame dataset directory being written, one shard per scene."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.shards = ShardStore(self.root, "frames")
        self.frames_dir = self.root / "frames"

    @staticmethod
    def shard_rel(scene: int) -> str:
        return f"frames/{shard_name(scene)}.tar"

    def shard_path(self, scene: int) -> Path:
        return self.shards.path(self.shard_rel(scene))

    def part_path(self, scene: int) -> Path:
        return self.shards.part_path(self.shard_rel(scene))

    @property
    def generator_path(self) -> Path:
        return self.root / "parts" / "generator.json"

    def read_generator(self) -> dict | None:
        if not self.generator_path.is_file():
            return None
        return json.loads(self.generator_path.read_text())

    def claim(self, generator: dict) -> None:
        """Tie this directory to ``generator``; DatasetError if it holds another's frames. A
        claim with no finished shard yet (a run that failed early) is simply replaced."""
        existing = self.read_generator()
        if existing is None:
            if (self.root / "manifest.json").exists() or any(self.frames_dir.glob("*.tar")):
                raise DatasetError(f"{self.root}: holds frames without {self.generator_path.name}; use another --out")
        elif existing != generator and (self.completed_scenes() or (self.root / "manifest.json").exists()):
            diff = sorted(k for k in set(existing) | set(generator) if existing.get(k) != generator.get(k))
            raise DatasetError(
                f"{self.root}: holds a dataset made with other arguments (differs in {', '.join(diff)}); "
                "use another --out or the same arguments"
            )
        if existing != generator:
            write_json_atomic(self.generator_path, generator)

    def completed_scenes(self) -> list[int]:
        scenes = (int(tar.stem.split("-")[1]) for tar in self.frames_dir.glob("frames-*.tar"))
        return sorted(s for s in scenes if self.shards.is_complete(self.shard_rel(s)))

    def write_shard(self, scene: int, frames: Iterable[Frame], jpeg_quality: int) -> dict:
        """Write one scene's frames as a shard and its part; return the shard entry."""
        rel = self.shard_rel(scene)
        records = []

        def samples():
            for frame in frames:
                r = frame.record
                records.append(r)
                yield frame_key(r["scene"], r["video"], r["t"]), encode_frame(frame, jpeg_quality)

        def make_index(spans):
            return rows_to_table([index_row(r, rel, offsets) for r, offsets in zip(records, spans)])

        return self.shards.write_shard(rel, samples(), make_index)

    def read_part(self, scene: int) -> tuple[pa.Table, dict]:
        return self.shards.read_part(self.shard_rel(scene))

    def finalize(self, classes: dict[str, str]) -> dict:
        """Write frames.parquet and manifest.json from the completed shards; return the manifest."""
        scenes = self.completed_scenes()
        shards, index = self.shards.write_index([self.shard_rel(s) for s in scenes], "frames.parquet")
        videos = _count_videos(self.root / index["path"])
        manifest = {
            "kind": "frames",
            "schema_version": 1,
            "generator": self.read_generator(),
            "scene_ranges": scene_ranges(scenes),
            "counts": {"scenes": len(scenes), "videos": videos, "frames": index["rows"]},
            "classes": classes,
            "index": index,
            "shards": shards,
        }
        schemas.validate(manifest, "manifest", where=str(self.root / "manifest.json"))
        write_json_atomic(self.root / "manifest.json", manifest)
        return manifest


def _count_videos(index_path: Path) -> int:
    """Distinct (scene, video) in an index, read one row group (one shard's part) at a time:
    memory does not grow with the dataset (every row's ids as Python objects took ~40 B each)."""
    index, videos = pq.ParquetFile(index_path), set()
    for group in range(index.num_row_groups):
        ids = index.read_row_group(group, columns=["scene", "video"])
        key = ids.column("scene").to_numpy().astype(np.int64) * 1000 + ids.column("video").to_numpy()
        videos.update(np.unique(key).tolist())
    return len(videos)

"""Frames and their records: the ``Frame`` every source yields and every reader returns, its
encoding into tar fields, and its row in the Parquet index; a pair's record."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import orjson
import pyarrow as pa

from nrc_data.run.fileio import loads_json

from . import schemas
from .codecs import depth_to_png16, encode_png16, encode_rgb_jpeg
from .fields import DEPTH, DEPTH_SCALE, FIELDS, INST, MAPS, PAIR_CAMERAS, RECORD, RGB, SCHEMA_VERSION, frame_key


@dataclass
class Frame:
    """One frame, as a source yields it to be written and as a reader returns it.

    rgb (H, W, 3) uint8 RGB (None where a reader was not asked for it); depth (H, W) float
    z-depth in metres, 0 = invalid, or None; inst (H, W) uint16 instance ids, 0 = void, or
    None; record: the frame's json record (for a pair's side, that side's cameras and ids);
    key: its sample key (by default the record's).
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    inst: np.ndarray | None
    record: dict
    key: str = ""

    def __post_init__(self):
        if not self.key:
            self.key = frame_key(self.record["scene"], self.record["video"], self.record["t"])


def frame_record(scene: int, video: int, t: int, action: str, K, cam2world, width: int, height: int,
                 instances: dict | None = None, source: str | None = None, near_far=None) -> dict:
    """A frame's record as the contract lays it out (schemas/frame.schema.json); ``K`` (3, 3) and
    ``cam2world`` (4, 4) arrays or nested lists, ``instances`` {"<id>": {class_id, class_name}};
    an imported frame's ``source`` (its file as the source names it) and ``near_far`` (the
    source's z-depth bounds of the view, in the dataset's units) where given."""
    record = {"schema_version": SCHEMA_VERSION, "scene": scene, "video": video, "t": t, "action": action,
              "width": width, "height": height, "K": np.asarray(K, np.float64).tolist(),
              "cam2world": np.asarray(cam2world, np.float64).tolist(), "depth_scale": DEPTH_SCALE,
              "instances": {} if instances is None else instances}
    if source is not None:
        record["source"] = source
    if near_far is not None:
        record["near_far"] = [float(v) for v in near_far]
    return record


# The cameras' keys in a pair record, in its order, as the JSON text that precedes each value.
_K_SRC, _K_TGT, _SRC_POSE, _TGT_POSE = (f',"{name}":'.encode() for name in PAIR_CAMERAS)


def pair_record(pair_id: int, scene: int, video: int, src_t: int, tgt_t: int, src_key: str, tgt_key: str,
                angle_deg: float, baseline_m: float, covisibility: float | None, split: str,
                cameras: tuple[bytes, bytes, bytes, bytes]) -> bytes:
    """A pair's record as the contract lays it out (schemas/pair.schema.json), as its JSON bytes;
    ``cameras`` is the JSON text of K_src, K_tgt, src_cam2world and tgt_cam2world, each cut out
    of its frame's record (``camera_json``) and spliced in as it is: exact, and never parsed
    (the sharder's hot path)."""
    head = orjson.dumps({"schema_version": SCHEMA_VERSION, "pair_id": pair_id, "scene": scene, "video": video,
                         "src_t": src_t, "tgt_t": tgt_t, "src_key": src_key, "tgt_key": tgt_key,
                         "angle_deg": angle_deg, "baseline_m": baseline_m, "covisibility": covisibility,
                         "split": split})
    k_src, k_tgt, src_pose, tgt_pose = cameras
    return b"".join((head[:-1], _K_SRC, k_src, _K_TGT, k_tgt, _SRC_POSE, src_pose, _TGT_POSE, tgt_pose, b"}"))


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
            record = loads_json(raw)
            fragments = [dumps_json_value(record["K"]), dumps_json_value(record["cam2world"])]
            break
        fragments.append(raw[start + len(marker) - 2:end + 2])
    if any(b"N" in f or b"I" in f for f in fragments):  # NaN, Infinity: json.dumps writes them so
        raise ValueError("K or cam2world holds a non-finite value")
    return fragments[0], fragments[1]


def dumps_json_value(value) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


def encode_frame(frame: Frame, jpeg_quality: int) -> list[tuple[str, bytes]]:
    """The tar members of one frame sample, in their order in the shard; rgb.jpg at ``jpeg_quality``."""
    members = [(RGB.members()[0], encode_rgb_jpeg(frame.rgb, jpeg_quality))]
    if frame.depth is not None:
        members.append((DEPTH.members()[0], encode_png16(depth_to_png16(frame.depth))))
    if frame.inst is not None:
        members.append((INST.members()[0], encode_png16(frame.inst)))
    members.append((RECORD, dumps_record(frame.record)))
    return members


def index_row(record: dict, shard: str, offsets: dict[str, tuple[int, int]]) -> dict:
    """One frames.parquet row; ``offsets`` maps a member name ("rgb.jpg", ...) to (offset, size)."""
    K = record["K"]
    rgb_name = next(name for name in offsets if name in RGB.members())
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
    members = {RGB.name: rgb_name, **{name: FIELDS[name].members()[0] for name in MAPS}, RECORD: RECORD}
    for column, member in members.items():
        offset, size = offsets.get(member, (None, None))
        row[f"{column}_offset"], row[f"{column}_size"] = offset, size
    return row


def rows_to_table(rows: list[dict]) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=schemas.index_schema("frames"))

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
from .fields import (DEPTH, DEPTH_SCALE, FIELDS, PAIR_CAMERAS, POSED, RECORD, RGB, SCHEMA_VERSION, UNPOSED_VERSION,
                     Field, frame_key)


@dataclass
class Frame:
    """One frame, as a source yields it to be written and as a reader returns it: its record
    (the frame's json record; for a pair's side, that side's cameras and ids), its ``fields``
    (field name -> values, as FIELDS holds them in a Frame: rgb (H, W, 3) uint8 RGB, depth (H, W)
    float z-depth in metres with 0 = invalid, inst (H, W) uint16 instance ids with 0 = void),
    those it has (a reader's, those it was asked for), and its sample key (by default the
    record's). Each field is an attribute too: ``frame.depth``, None where the frame has none."""

    record: dict
    fields: dict[str, np.ndarray]
    key: str = ""

    def __post_init__(self):
        unknown = set(self.fields) - set(FIELDS)
        if unknown:
            raise ValueError(f"unknown frame fields {sorted(unknown)} (the fields are {', '.join(FIELDS)})")
        self.fields = {name: values for name, values in self.fields.items() if values is not None}
        if not self.key:
            self.key = frame_key(self.record["scene"], self.record["video"], self.record["t"])

    def __getattr__(self, name: str):
        if name in FIELDS:  # only called for names that are no attribute: the table's fields
            return self.__dict__.get("fields", {}).get(name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name: str, value) -> None:
        if name not in FIELDS:
            super().__setattr__(name, value)
        elif value is None:
            self.fields.pop(name, None)
        else:
            self.fields[name] = value


def to_stored(field: Field, values: np.ndarray) -> np.ndarray:
    """A Frame's values of ``field`` as its member stores them: cast, or for a field held in
    units, quantized to round(value / scale) + zero, with the field's none (``zero``) for a value
    the stored type cannot hold (depth past 65.535 m, or under 0.5 mm) or not finite."""
    if not field.in_units:
        return np.asarray(values).astype(field.stored, copy=False)
    with np.errstate(over="ignore"):  # past float32's range: inf, invalid like any other far value
        q = np.rint(values / field.scale)
    if field.zero:
        q += field.zero
    limits = np.iinfo(field.stored)
    q[(q > limits.max) | ~np.isfinite(q) | (q < limits.min)] = field.zero
    return q.astype(field.stored)


def from_stored(field: Field, stored: np.ndarray, scale: float | None = None, dtype=np.float64) -> np.ndarray:
    """A field's stored values as a Frame holds them: for a field held in units, (stored - zero)
    * ``scale`` (default the field's) as ``dtype``; else the stored values."""
    if not field.in_units:
        return stored
    values = stored.astype(dtype)
    if field.zero:
        values -= field.zero
    return values * (field.scale if scale is None else scale)


def depth_range_loss(depth_m: np.ndarray) -> tuple[int, int]:
    """(valid, lost) of a (H, W) metres map: its depths > 0 (inf included, NaN not), and how
    many of those depth.png stores as 0 = no depth (past 65.535 m, or under 0.5 mm)."""
    valid = depth_m > 0
    return int(valid.sum()), int((valid & (to_stored(DEPTH, depth_m) == 0)).sum())


def frame_record(scene: int, video: int, t: int, action: str, K, cam2world, width: int, height: int,
                 instances: dict | None = None, source: str | None = None, near_far=None) -> dict:
    """A frame's record as the contract lays it out (schemas/frame.schema.json); ``K`` (3, 3) and
    ``cam2world`` (4, 4) arrays or nested lists, or ``cam2world`` None for a frame without a pose
    (version 3: ``"posed": false`` over an identity cam2world; a posed frame's record stays
    version 2's bytes), ``instances`` {"<id>": {class_id, class_name}}; an imported frame's
    ``source`` (its file as the source names it) and ``near_far`` (the source's z-depth bounds
    of the view, in the dataset's units) where given."""
    posed = cam2world is not None
    record = {"schema_version": SCHEMA_VERSION if posed else UNPOSED_VERSION, "scene": scene, "video": video,
              "t": t, "action": action, "width": width, "height": height, "K": np.asarray(K, np.float64).tolist(),
              "cam2world": np.asarray(cam2world if posed else np.eye(4), np.float64).tolist(),
              "depth_scale": DEPTH_SCALE, "instances": {} if instances is None else instances}
    if not posed:
        record[POSED] = False
    if source is not None:
        record["source"] = source
    if near_far is not None:
        record["near_far"] = [float(v) for v in near_far]
    return record


def is_posed(record: dict) -> bool:
    """Does a frame record have a pose (every record before version 3 does)?"""
    return record.get(POSED, True) is not False


def own_view_pose(record: dict) -> np.ndarray:
    """(4, 4) float64: the cam2world a frame is rendered from in its own view: its record's, or
    for a frame without a pose the identity (its camera frame as the world), never the record's
    placeholder."""
    return np.array(record["cam2world"], np.float64) if is_posed(record) else np.eye(4)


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
    """The tar members of one frame sample, in their order in the shard: each field the frame
    has, by its codec (rgb.jpg at ``jpeg_quality``), then its record."""
    members = [(f.members()[0], f.codec.encode(to_stored(f, frame.fields[name]), jpeg_quality))
               for name, f in FIELDS.items() if name in frame.fields]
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
    if not is_posed(record):
        row[POSED] = False  # the column is only in the index of a dataset holding unposed frames
    for f in FIELDS.values():
        member = next((m for m in f.members() if m in offsets), None)
        if member is None and f.opt_in:
            continue  # an opt-in field's columns are only where frames have it
        row[f"{f.name}_offset"], row[f"{f.name}_size"] = offsets.get(member, (None, None))
    row[f"{RECORD}_offset"], row[f"{RECORD}_size"] = offsets[RECORD]
    return row


def rows_to_table(rows: list[dict]) -> pa.Table:
    """frames.parquet rows as a table in the index schema (with the opt-in fields' columns where
    a row has them, and ``posed`` where a frame has no pose: true for the others)."""
    held = [name for name, f in FIELDS.items() if f.opt_in and any(f"{name}_offset" in row for row in rows)]
    if any(POSED in row for row in rows):
        held.append(POSED)
        rows = [{**row, POSED: row.get(POSED, True)} for row in rows]
    return pa.Table.from_pylist(rows, schema=schemas.index_schema("frames", held))

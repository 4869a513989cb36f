"""Reading indexed frames and pairs by offset: one ``pread`` a field, shards kept open.

``frame(row)`` and ``pair(row)`` decode what an index row points at into ``Frame``s, naming the
shard and key of a field that does not decode; ``read`` gives a field's bytes as stored.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import loads_json

from .fields import DEPTH_SCALE, FIELDS, RECORD, SIDES, parse_frame_key, unread_version
from .records import Frame, from_stored


class FrameReader:
    """Reads fields of indexed frames (or pairs) by offset, one ``pread`` each, keeping shards open."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._fds: dict[str, int] = {}

    def read(self, row: dict, field: str) -> bytes:
        """The bytes of one field ("rgb", "depth", "inst", "json"; a pair's "src", "tgt_depth", ...)
        of an index row."""
        offset, size = row.get(f"{field}_offset"), row.get(f"{field}_size")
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

    def frame(self, row: dict, fields: Sequence[str] = tuple(FIELDS), float_dtype=np.float64) -> Frame:
        """The frame of a frames.parquet ``row``: its record, and each of ``fields`` it holds
        decoded (absent where it has none, or was not asked for); the fields held in units (depth
        in metres) as ``float_dtype``, by the scale its record says. DatasetError naming the
        shard and frame if a field does not decode or its record lacks its scale."""
        record = self.record(row)
        for name in fields:
            key = FIELDS[name].record_scale
            if key and row.get(f"{name}_offset") is not None and not isinstance(
                    record.get(key) if isinstance(record, dict) else None, (int, float)):
                raise DatasetError(f"{self.root / row['shard']}: frame {row['key']}: bad {RECORD} field (no {key})")
        return self._frame(row, "frame", {name: name for name in fields}, record, row["key"], float_dtype)

    def pair(self, row: dict, fields: Sequence[str] = tuple(FIELDS),
             float_dtype=np.float64) -> tuple[Frame, Frame, dict]:
        """(source, target, pair record) of a pairs.parquet ``row``, as ``frame`` decodes a frame;
        each side's record holds its ids (scene, video, t: from its frame key, since a nearest
        pair's source may come from another video than the record's, the target's), ``K`` and
        ``cam2world``."""
        record = self.record(row, "pair")
        frames = []
        for side in SIDES:
            try:
                key = record[f"{side}_key"]
                scene, video, t = parse_frame_key(key)
                side_record = {"scene": scene, "video": video, "t": t, "K": record[f"K_{side}"],
                               "cam2world": record[f"{side}_cam2world"], "depth_scale": DEPTH_SCALE}
            except (KeyError, TypeError) as e:
                raise DatasetError(f"{self.root / row['shard']}: pair {row['key']}: bad {RECORD} field "
                                   f"(no {e})") from None
            except ValueError as e:
                raise DatasetError(f"{self.root / row['shard']}: pair {row['key']}: bad {RECORD} field ({e})") from None
            columns = {name: FIELDS[name].in_pair(side) for name in fields}
            frames.append(self._frame(row, "pair", columns, side_record, key, float_dtype))
        return frames[0], frames[1], record

    def record(self, row: dict, what: str = "frame"):
        """The JSON record of an index row, a frame's (or with ``what`` "pair" a pair's);
        DatasetError naming the shard and key if it does not parse or is of a schema version
        this nrc does not read (READ_VERSIONS)."""
        record = self._decoded(row, RECORD, what, loads_json)
        problem = unread_version(record)
        if problem:
            raise DatasetError(f"{self.root / row['shard']}: {what} {row['key']}: {problem}")
        return record

    def _frame(self, row: dict, what: str, columns: dict[str, str], record: dict, key: str, float_dtype) -> Frame:
        """A Frame of the fields ``columns`` maps (field name -> the row's column) to, each decoded
        by its codec, those in units scaled by the record's scale (``Field.record_scale``)."""
        fields = {}
        for name, column in columns.items():
            field = FIELDS[name]
            stored = self._decoded(row, column, what, field.codec.decode)
            if stored is not None:
                scale = record[field.record_scale] if field.in_units and field.record_scale else None
                fields[name] = from_stored(field, stored, scale, float_dtype)
        return Frame(record, fields, key)

    def _decoded(self, row: dict, column: str, what: str, decode: Callable[[bytes], object]):
        """``decode`` of the row's field ``column``; None if the row has none."""
        if row.get(f"{column}_offset") is None:
            return None
        try:
            return decode(self.read(row, column))
        except (ValueError, KeyError, TypeError) as e:  # a broken image, JSON or record field
            raise DatasetError(f"{self.root / row['shard']}: {what} {row['key']}: bad {column} field ({e})") from None

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

"""Reading indexed frames by offset: one ``pread`` a field, shards kept open."""

from __future__ import annotations

import os
from pathlib import Path

from nrc_data.run.errors import DatasetError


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

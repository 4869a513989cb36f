"""The frame index as the sharder reads it: frames.parquet's columns as arrays, in video order."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from nrc_data.contract.fields import FIELDS
from nrc_data.contract.manifest import load_index
from nrc_data.geometry.camera import rigid_mask
from nrc_data.run.errors import DatasetError


@dataclass
class FrameIndex:
    """Columns of frames.parquet as arrays, rows in (scene, video, t) order."""

    table: pa.Table
    scene: np.ndarray  # (N,)
    video: np.ndarray
    t: np.ndarray
    cam2world: np.ndarray  # (N, 4, 4) float64
    held: tuple[str, ...]  # the fields every frame has (rgb among them), in sample order

    @classmethod
    def load(cls, root: Path, manifest: dict) -> "FrameIndex":
        table = load_index(root, manifest)
        scene = table.column("scene").to_numpy().astype(np.int64)
        video = table.column("video").to_numpy().astype(np.int64)
        t = table.column("t").to_numpy().astype(np.int64)
        order = np.lexsort((t, video, scene))
        if not np.array_equal(order, np.arange(len(order))):
            table, scene, video, t = table.take(order), scene[order], video[order], t[order]
        flat = table.column("cam2world").combine_chunks().flatten().to_numpy()
        cam2world = flat.reshape(-1, 4, 4).astype(np.float64)
        rigid = rigid_mask(cam2world)
        if not rigid.all():  # angles, baselines and co-visibility assume rigid poses
            raise DatasetError(f"{Path(root) / manifest['index']['path']}: frame {table.column('key')[int(np.argmin(rigid))].as_py()} "
                               f"has a cam2world that is not a rigid transform; see nrc-data verify {root}")
        held = tuple(name for name, f in FIELDS.items() if not f.is_map  # the image: in every frame
                     or (len(table) and f"{name}_offset" in table.column_names
                         and table.column(f"{name}_offset").null_count == 0))
        return cls(table, scene, video, t, cam2world, held)

    def holds(self, field: str) -> bool:
        """Does every frame have ``field`` (a field name)?"""
        return field in self.held

    def videos(self) -> list[tuple[int, int, int, int]]:
        """(scene, video, first row, frame count) per video."""
        key = self.scene * 1000 + self.video
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        counts = np.diff(np.r_[starts, len(key)])
        return [(int(self.scene[s]), int(self.video[s]), int(s), int(c)) for s, c in zip(starts, counts)]

    def rows(self, indices) -> list[dict]:
        return self.table.take(pa.array(indices, pa.int64())).to_pylist()

    def columns(self, indices, names: list[str] | None = None) -> dict[str, list]:
        table = self.table if names is None else self.table.select(names)
        return table.take(pa.array(indices, pa.int64())).to_pydict()

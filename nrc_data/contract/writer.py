"""The frame store: a frame dataset directory of the contract, written one shard per scene.

```
DATA/manifest.json              kind "frames": generator, counts, shards with sha256
DATA/frames.parquet             one row per frame, with each field's offset inside its tar
DATA/frames/frames-000007.tar   one shard per scene, the samples of each video in order
DATA/parts/frames/frames-000007.parquet  the shard's index rows and checksum (for resume and merge)
DATA/parts/generator.json       the configuration every shard of DATA was made with
```

An imported scene's part also says where the scene came from (its source name, its videos',
what the import dropped); ``finalize`` lists that in the manifest's ``sources``.

Shards and parts are written by ``store.ShardStore`` (part first, both atomically), so a run
killed at any moment leaves complete shards or none. ``finalize`` derives frames.parquet and the manifest from
the parts, so they depend only on which shards exist, never on how or where they were made.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from nrc_data.run.claim import claim_output
from nrc_data.run.fileio import read_json, write_json_atomic

from . import schemas
from .fields import POSED, SCHEMA_VERSION, UNPOSED_VERSION, frame_key, shard_name
from .manifest import DATASET_KINDS, INDEX_NAMES, MANIFEST, dataset_kind, scene_ranges
from .records import Frame, encode_frame, index_row, rows_to_table
from .store import ShardStore

SOURCE_METADATA = "nrc_source"  # an imported shard's part: where its scene came from
MANIFEST_SOURCE_KEYS = ("name", "videos", "dropped", "to_source")  # what the manifest's sources show of it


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
        return read_json(self.generator_path)

    def claim(self, generator: dict) -> None:
        """Tie this directory to ``generator`` (see run/claim.py); DatasetError if it holds
        another's frames. A claim with no finished shard yet (a run that failed early) is replaced."""
        def mismatch(existing: dict) -> str:
            diff = sorted(k for k in set(existing) | set(generator) if existing.get(k) != generator.get(k))
            return (f"holds a dataset made with other arguments (differs in {', '.join(diff)}); "
                    "use another `out` or the same arguments")

        def foreign() -> str | None:
            kind = dataset_kind(self.root)
            if kind not in (None, DATASET_KINDS["frames"]):  # a pair dataset is no frames without a claim
                return f"holds {kind}; use another `out`"
            if kind or any(self.frames_dir.glob("*.tar")):
                return f"holds frames without {self.generator_path.name}; use another `out`"
            return None

        claim_output(self.root, self.generator_path, generator, foreign=foreign, mismatch=mismatch,
                     started=lambda: bool(self.completed_scenes()) or (self.root / MANIFEST).exists())

    def completed_scenes(self) -> list[int]:
        scenes = (int(tar.stem.split("-")[1]) for tar in self.frames_dir.glob("frames-*.tar"))
        return sorted(s for s in scenes if self.shards.is_complete(self.shard_rel(s)))

    def write_shard(self, scene: int, frames: Iterable[Frame], jpeg_quality: int,
                    source: Callable[[], dict] | None = None) -> dict:
        """Write one scene's frames as a shard and its part; return the shard entry. An imported
        scene's ``source()``, called once its frames are written, says where they came from:
        {name, videos, dropped?, to_source?} as the manifest's ``sources`` lists it, and any
        other key (an import's full report) for the part alone (``read_source``)."""
        rel = self.shard_rel(scene)
        records = []

        def samples():
            for frame in frames:
                r = frame.record
                records.append(r)
                yield frame_key(r["scene"], r["video"], r["t"]), encode_frame(frame, jpeg_quality)

        def make_index(spans):
            return rows_to_table([index_row(r, rel, offsets) for r, offsets in zip(records, spans)])

        describe = None if source is None else lambda: {SOURCE_METADATA: source()}
        return self.shards.write_shard(rel, samples(), make_index, describe)

    def read_part(self, scene: int) -> tuple[pa.Table, dict]:
        return self.shards.read_part(self.shard_rel(scene))

    def read_source(self, scene: int) -> dict | None:
        """What the scene's ``source()`` said when its shard was written (None: not an import)."""
        return self.shards.read_part_metadata(self.shard_rel(scene), SOURCE_METADATA)

    def finalize(self, classes: dict[str, str]) -> dict:
        """Write frames.parquet and manifest.json from the completed shards; return the manifest."""
        scenes = self.completed_scenes()
        shards, index = self.shards.write_index([self.shard_rel(s) for s in scenes], INDEX_NAMES["frames"])
        videos = _count_videos(self.root / index["path"])
        unposed = count_unposed(self.root / index["path"])
        counts = {"scenes": len(scenes), "videos": videos, "frames": index["rows"], **({"unposed": unposed} if unposed else {})}
        manifest = {
            "kind": "frames",
            "schema_version": UNPOSED_VERSION if unposed else SCHEMA_VERSION,  # posed data: version 2's bytes
            "generator": self.read_generator(),
            "scene_ranges": scene_ranges(scenes),
            "counts": counts,
            "classes": classes,
            "index": index,
            "shards": shards,
        }
        sources = {str(s): source for s in scenes if (source := self.read_source(s)) is not None}
        if sources:
            manifest["sources"] = {s: {k: v for k, v in source.items() if k in MANIFEST_SOURCE_KEYS}
                                   for s, source in sources.items()}
        schemas.validate(manifest, "manifest", where=str(self.root / MANIFEST))
        write_json_atomic(self.root / MANIFEST, manifest)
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


def count_unposed(index_path: Path) -> int:
    """Frames of an index without a pose (its ``posed`` column false; none without the column),
    read one row group at a time."""
    index = pq.ParquetFile(index_path)
    if POSED not in index.schema_arrow.names:
        return 0
    return sum(pc.sum(pc.invert(index.read_row_group(g, columns=[POSED]).column(POSED).fill_null(True))).as_py() or 0
               for g in range(index.num_row_groups))

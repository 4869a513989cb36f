"""Shards with their index parts, written so that an interrupted run resumes cleanly.

A shard ``ROOT/<rel>.tar`` has a part ``ROOT/parts/<rel>.parquet`` holding its index rows and
its manifest entry (path, sha256, bytes, samples). The part is renamed into place before the
tar, both atomically, so a tar under its final name always has its part: a run killed at any
moment leaves complete shards or none, and the next run redoes only missing shards.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.run.fileio import atomic_path, fsync_path, parse_json, remove_stale_temps, sha256_file

from . import schemas
from .tar import TarShardWriter

FLUSH_BYTES = 4 << 20  # a shard goes to disk in steps of this while it is written

# One sample to write: its key and its (field name, bytes) members.
Sample = tuple[str, list[tuple[str, bytes]]]
# Where each member of each sample landed: per sample, {field name: (offset, size)}.
Spans = list[dict[str, tuple[int, int]]]


class ShardStore:
    def __init__(self, root: Path, kind: str):
        self.root = Path(root)
        self.kind = kind  # "frames" or "pairs": which index schema the parts follow

    def path(self, rel: str) -> Path:
        return self.root / rel

    def part_path(self, rel: str) -> Path:
        return self.root / "parts" / (rel.removesuffix(".tar") + ".parquet")

    def is_complete(self, rel: str) -> bool:
        return self.path(rel).is_file() and self.part_path(rel).is_file()

    def remove_stale_temps(self, *dirs: str) -> None:
        for d in dirs:
            remove_stale_temps(self.root / d)
            remove_stale_temps(self.root / "parts" / d)

    def write_shard(self, rel: str, samples: Iterable[Sample], make_index: Callable[[Spans], pa.Table],
                    describe: Callable[[], dict[str, dict]] | None = None) -> dict:
        """Write one shard and its part; return its manifest entry.

        ``make_index(spans)`` is called once all samples are written and returns the shard's
        index rows (in the index schema of this store's kind); so is ``describe()``, whose
        {name: JSON object} the part keeps beside the entry (``read_part_metadata``)."""
        spans: Spans = []
        with atomic_path(self.path(rel)) as tmp_tar, ThreadPoolExecutor(1) as flusher:
            # The tar goes to disk in the background as it is written (every FLUSH_BYTES), so
            # that its final fsync, and the index part made meanwhile, find little left to do.
            flushed, flushed_to = None, 0
            with open(tmp_tar, "wb") as f:
                writer = TarShardWriter(f)
                for key, members in samples:
                    offsets = writer.add_members([(f"{key}.{name}", data) for name, data in members])
                    spans.append({name: (offset, len(data)) for offset, (name, data) in zip(offsets, members)})
                    if writer.offset - flushed_to >= FLUSH_BYTES and (flushed is None or flushed.done()):
                        if flushed is not None:
                            flushed.result()  # re-raises a failed flush
                        f.flush()
                        flushed, flushed_to = flusher.submit(_datasync, f.fileno()), writer.offset
                writer.close()
                if flushed is not None:
                    flushed.result()
            flushed = flusher.submit(fsync_path, tmp_tar)
            entry = {"path": rel, "sha256": writer.sha256.hexdigest(), "bytes": writer.offset, "samples": len(spans)}
            table = make_index(spans)
            table = table.cast(schemas.index_schema(self.kind, schemas.held_fields(table.schema)))
            extra = {name: json.dumps(value, sort_keys=True) for name, value in (describe() if describe else {}).items()}
            table = table.replace_schema_metadata({"nrc_shard": json.dumps(entry, sort_keys=True), **extra})
            with atomic_path(self.part_path(rel)) as tmp_part:
                pq.write_table(table, tmp_part)
                flushed.result()  # a failed flush fails the shard before its part is in place
        return entry

    def read_part(self, rel: str) -> tuple[pa.Table, dict]:
        path = self.part_path(rel)
        table = pq.read_table(path)
        entry = parse_json(table.schema.metadata[b"nrc_shard"], f"{path}: its nrc_shard metadata is not JSON")
        return table.replace_schema_metadata(None), entry

    def read_part_metadata(self, rel: str, name: str) -> dict | None:
        """What ``describe`` gave the part under ``name`` (None where it gave nothing)."""
        path = self.part_path(rel)
        value = (pq.read_schema(path).metadata or {}).get(name.encode())
        return None if value is None else parse_json(value, f"{path}: its {name} metadata is not JSON")

    def write_index(self, rels: list[str], name: str) -> tuple[list[dict], dict]:
        """Concatenate the parts of ``rels``, in order, into the index ``ROOT/name``, one part
        in memory at a time; return the shards' manifest entries and the index's entry. The
        index has the columns of every opt-in field a part has (null in the parts without)."""
        entries, n_rows = [], 0
        path = self.root / name
        held = {f for rel in rels for f in schemas.held_fields(pq.read_schema(self.part_path(rel)))}
        schema = schemas.index_schema(self.kind, held)
        with atomic_path(path) as tmp:
            with pq.ParquetWriter(tmp, schema) as writer:
                for rel in rels:
                    table, entry = self.read_part(rel)
                    if table.schema != schema:  # a part without some opt-in field: its columns null
                        table = pa.table([table.column(c.name) if c.name in table.schema.names
                                          else pa.nulls(table.num_rows, c.type) for c in schema], schema=schema)
                    writer.write_table(table)
                    entries.append(entry)
                    n_rows += table.num_rows
        return entries, {"path": name, "sha256": sha256_file(path), "rows": n_rows}


def _datasync(fd: int) -> None:
    (getattr(os, "fdatasync", None) or os.fsync)(fd)  # macOS has no fdatasync

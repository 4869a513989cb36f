"""Shards with their index parts (contract/store.py): written atomically, part first, flushed
as they are written; a shard is complete only with its part; the index is the parts
concatenated in order."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from nrc_data.contract import schemas
from nrc_data.contract.records import frame_record, index_row, rows_to_table
from nrc_data.contract.store import ShardStore
from nrc_data.contract.tar import iter_samples_in


SAMPLES = [(f"p{i:09d}", [("src.jpg", bytes([i]) * (700 + i)), ("json", b'{"i":%d}' % i)]) for i in range(40)]


def write_with(tmp_path, name):
    from nrc_data.contract import schemas, store

    shards = store.ShardStore(tmp_path / name, "pairs")
    shards.write_shard("train/pairs-000000.tar", SAMPLES, lambda spans: schemas.index_schema("pairs").empty_table())
    return shards


def test_flushing_as_it_writes_leaves_the_same_shard(tmp_path, monkeypatch):
    from nrc_data.contract import store

    once = write_with(tmp_path, "once")
    monkeypatch.setattr(store, "FLUSH_BYTES", 1000)  # a background flush every sample or two
    often = write_with(tmp_path, "often")
    rel = "train/pairs-000000.tar"
    assert often.path(rel).read_bytes() == once.path(rel).read_bytes()
    assert often.part_path(rel).read_bytes() == once.part_path(rel).read_bytes()


@pytest.mark.parametrize("failing", ["fsync_path", "fdatasync"])
def test_a_shard_whose_flush_fails_is_not_completed(tmp_path, monkeypatch, failing):
    from nrc_data.contract import store

    def fail(*args):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(store, "FLUSH_BYTES", 1000)
    monkeypatch.setattr(*(("nrc_data.contract.store.fsync_path", fail) if failing == "fsync_path" else ("os.fdatasync", fail)))
    with pytest.raises(OSError, match="Input/output"):
        write_with(tmp_path, "d")
    assert not store.ShardStore(tmp_path / "d", "pairs").is_complete("train/pairs-000000.tar")
    assert not list(tmp_path.rglob("*.tar")) and not list(tmp_path.rglob("*.parquet"))


def frame_samples(scene: int, n: int):
    """The records of ``n`` frames of ``scene`` and their samples (a made-up rgb.jpg and the record)."""
    records = [frame_record(scene, 0, t, "MoveAhead", np.eye(3), np.eye(4), 4, 3) for t in range(n)]
    samples = [(f"s{scene:06d}_v00_t{t:04d}", [("rgb.jpg", bytes([scene, t]) * (300 + t)),
                                               ("json", json.dumps(r).encode())])
               for t, r in enumerate(records)]
    return records, samples


def write_scene(shards: ShardStore, scene: int, n: int, samples=None):
    rel = f"frames/frames-{scene:06d}.tar"
    records, made = frame_samples(scene, n)
    entry = shards.write_shard(rel, made if samples is None else samples,
                               lambda spans: rows_to_table([index_row(r, rel, s) for r, s in zip(records, spans)]))
    return rel, made, entry


def files(root):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def test_a_shard_lands_after_its_part_and_both_say_what_the_shard_holds(tmp_path, monkeypatch):
    import nrc_data.run.fileio as fileio

    renamed, replace = [], fileio.os.replace

    def recording(src, dst):
        renamed.append(Path(dst).relative_to(tmp_path).as_posix())
        replace(src, dst)

    monkeypatch.setattr(fileio.os, "replace", recording)
    shards = ShardStore(tmp_path, "frames")
    rel, samples, entry = write_scene(shards, 1, 3)
    monkeypatch.undo()
    assert renamed == ["parts/frames/frames-000001.parquet", "frames/frames-000001.tar"]  # the part first
    assert files(tmp_path) == sorted(renamed)  # no temporary left
    data = (tmp_path / rel).read_bytes()
    assert entry == {"path": rel, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data), "samples": 3}
    table, part_entry = shards.read_part(rel)
    assert part_entry == entry and table.schema == schemas.index_schema("frames")
    read = [(key, {field: data[o:o + n] for field, o, n in members}) for key, members in iter_samples_in(data)]
    assert read == [(key, dict(members)) for key, members in samples]
    for row, (key, members) in zip(table.to_pylist(), samples):  # the index rows point at the members' bytes
        assert row["key"] == key and row["rgb_name"] == "rgb.jpg" and row["depth_offset"] is None
        for column, member in (("rgb", "rgb.jpg"), ("json", "json")):
            offset, size = row[f"{column}_offset"], row[f"{column}_size"]
            assert data[offset:offset + size] == dict(members)[member]


@pytest.mark.parametrize("where", ["samples", "index"])
def test_a_shard_that_fails_while_it_is_written_leaves_nothing_under_its_names(tmp_path, where):
    shards = ShardStore(tmp_path, "frames")
    _, samples = frame_samples(2, 3)

    def failing():
        yield samples[0]
        if where == "samples":
            raise RuntimeError("render failed")
        yield from samples[1:]

    def broken_index(spans):
        raise RuntimeError("render failed")

    with pytest.raises(RuntimeError, match="render failed"):
        if where == "samples":
            write_scene(shards, 2, 3, failing())
        else:  # the tar is written whole, its part fails: the tar must not land without it
            shards.write_shard("frames/frames-000002.tar", samples, broken_index)
    assert files(tmp_path) == [] and not shards.is_complete("frames/frames-000002.tar")


def test_a_shard_without_its_part_or_a_part_without_its_shard_is_not_complete(tmp_path):
    shards = ShardStore(tmp_path, "frames")
    rel, _, _ = write_scene(shards, 0, 2)
    assert shards.is_complete(rel) and not shards.is_complete("frames/frames-000001.tar")
    part = shards.part_path(rel)
    part.rename(part.with_name("moved"))
    assert not shards.is_complete(rel)
    part.with_name("moved").rename(part)
    shards.path(rel).unlink()
    assert not shards.is_complete(rel)


def test_what_an_interrupted_write_left_is_removed_and_finished_shards_kept(tmp_path):
    shards = ShardStore(tmp_path, "frames")
    rel, _, _ = write_scene(shards, 0, 2)
    for stale in ("frames/.frames-000001.tar.tmp", "parts/frames/.frames-000001.parquet.tmp"):
        (tmp_path / stale).write_bytes(b"half")
    shards.remove_stale_temps("frames")
    assert files(tmp_path) == ["frames/frames-000000.tar", "parts/frames/frames-000000.parquet"]
    assert shards.is_complete(rel)


def test_write_index_concatenates_the_parts_in_the_order_given_one_row_group_each(tmp_path):
    shards = ShardStore(tmp_path, "frames")
    written = {scene: write_scene(shards, scene, n) for scene, n in ((0, 2), (1, 3), (2, 1))}
    order = [2, 0, 1]
    entries, index = shards.write_index([written[s][0] for s in order], "frames.parquet")
    assert entries == [written[s][2] for s in order]
    data = (tmp_path / "frames.parquet").read_bytes()
    assert index == {"path": "frames.parquet", "sha256": hashlib.sha256(data).hexdigest(), "rows": 6}
    table = pq.read_table(tmp_path / "frames.parquet")
    assert table.column("key").to_pylist() == [key for s in order for key, _ in written[s][1]]
    assert table.schema == schemas.index_schema("frames")  # the parts' manifest entries are not carried
    groups = pq.ParquetFile(tmp_path / "frames.parquet")
    assert [groups.metadata.row_group(g).num_rows for g in range(groups.num_row_groups)] == [1, 2, 3]

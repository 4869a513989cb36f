"""Shards with their index parts (contract/store.py): written atomically, part first, flushed
as they are written; the index is the parts concatenated."""

import pytest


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

"""The contract's fields and names (contract/fields.py): member names of a frame sample and a pair
sample as documented, and as collect and shard actually write them."""

import json

import pyarrow.parquet as pq

from nrc_data.contract.fields import (
    DEFAULT_FIELDS,
    DEPTH,
    FIELDS,
    INST,
    NORMAL,
    PAIR_FIELDS,
    PAIR_IMAGES,
    PAIR_MAPS,
    RECORD,
    RGB,
    SIDES,
    frame_key,
    frame_members,
    pair_key,
    pair_members,
    shard_name,
)
from nrc_data.contract.tar import iter_samples_in


def test_member_names_of_a_frame_sample_and_a_pair_sample():
    assert list(FIELDS) == ["rgb", "depth", "inst", "normal"] and SIDES == ("src", "tgt") and RECORD == "json"
    assert DEFAULT_FIELDS == ("rgb", "depth", "inst")  # normals are opt-in (collect --fields)
    assert (RGB.members(), DEPTH.members(), INST.members(), NORMAL.members()) == (
        ("rgb.jpg", "rgb.png"), ("depth.png",), ("inst.png",), ("normal.png",))
    assert frame_members() == {"rgb.jpg", "rgb.png", "depth.png", "inst.png", "normal.png", "json"}
    assert [RGB.in_pair(side) for side in SIDES] == ["src", "tgt"] and DEPTH.in_pair("tgt") == "tgt_depth"
    assert RGB.pair_members("tgt") == ("tgt.jpg", "tgt.png") and INST.pair_members("src") == ("src_inst.png",)
    assert pair_members() == {"src.jpg", "src.png", "tgt.jpg", "tgt.png", "src_depth.png", "tgt_depth.png",
                              "src_inst.png", "tgt_inst.png", "src_normal.png", "tgt_normal.png", "json"}
    assert PAIR_FIELDS == {"src": RGB, "tgt": RGB, "src_depth": DEPTH, "tgt_depth": DEPTH, "src_inst": INST,
                           "tgt_inst": INST, "src_normal": NORMAL, "tgt_normal": NORMAL}
    assert PAIR_IMAGES == ("src", "tgt") and PAIR_MAPS == {"depth": ("src_depth", "tgt_depth"),
                                                           "inst": ("src_inst", "tgt_inst"),
                                                           "normal": ("src_normal", "tgt_normal")}
    assert (frame_key(12, 3, 45), pair_key(678), shard_name(9)) == ("s000012_v03_t0045", "p000000678", "frames-000009")


def shard_samples(path):
    """(key, member names, record) of each sample of a shard, read by the contract's tar reader."""
    data = path.read_bytes()
    out = []
    for key, members in iter_samples_in(data, str(path)):
        record = next(json.loads(data[o:o + n]) for name, o, n in members if name == RECORD)
        out.append((key, {name for name, _, _ in members}, record))
    return out


def test_collect_writes_each_fields_first_member_and_the_names_it_keys_by(tiny_dataset):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    assert [s["path"] for s in manifest["shards"]] == [f"frames/{shard_name(s)}.tar" for s in range(3)]
    written = {FIELDS[name].members()[0] for name in DEFAULT_FIELDS} | {RECORD}
    samples = [s for entry in manifest["shards"] for s in shard_samples(tiny_dataset / entry["path"])]
    assert len(samples) == 72
    for key, members, record in samples:
        assert members == written and members <= frame_members()
        assert key == frame_key(record["scene"], record["video"], record["t"])
    columns = set(pq.read_schema(tiny_dataset / "frames.parquet").names)
    assert {f"{name}_{end}" for name in (*DEFAULT_FIELDS, RECORD) for end in ("offset", "size")} <= columns


def test_shard_writes_each_sides_fields_under_their_pair_names(tiny_pairs):
    manifest = json.loads((tiny_pairs / "manifest.json").read_text())
    written = {FIELDS[name].pair_members(side)[0] for name in DEFAULT_FIELDS for side in SIDES} | {RECORD}
    samples = [s for entry in manifest["shards"] for s in shard_samples(tiny_pairs / entry["path"])]
    assert len(samples) == manifest["counts"]["pairs"] > 0
    for key, members, record in samples:
        assert members == written and members <= pair_members()
        assert key == pair_key(record["pair_id"])
        assert record["src_key"] == frame_key(record["scene"], record["video"], record["src_t"])
    columns = set(pq.read_schema(tiny_pairs / "pairs.parquet").names)
    default = {FIELDS[name].in_pair(side) for name in DEFAULT_FIELDS for side in SIDES}
    assert {f"{name}_{end}" for name in (*default, RECORD) for end in ("offset", "size")} <= columns


def test_a_frame_key_parses_back_to_its_ids_past_t_9999_and_anything_else_is_refused():
    import pytest

    from nrc_data.contract.fields import frame_key, parse_frame_key

    for ids in ((0, 0, 0), (123456, 7, 9999), (3, 12, 123456)):
        assert parse_frame_key(frame_key(*ids)) == ids
    for bad in ("s1_v0_t0", "s000000_v00_t0000x", "p000000001", ""):
        with pytest.raises(ValueError, match="is not a frame key"):
            parse_frame_key(bad)

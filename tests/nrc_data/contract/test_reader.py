"""Reading indexed frames and pairs by offset (contract/reader.py): frame() and pair() decode what
the shards hold, and a damaged field is a DatasetError naming its shard and key."""

import json
import re
import shutil

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import read_field

from nrc_data.contract.reader import FrameReader
from nrc_data.run.errors import DatasetError


def stored(root, row, column):
    """The bytes of field ``column`` of an index row, read from its shard by hand."""
    with open(root / row["shard"], "rb") as f:
        f.seek(row[f"{column}_offset"])
        return f.read(row[f"{column}_size"])


def opencv(root, row, column):
    """That field's image as OpenCV decodes it, unchanged (colour as BGR, 16-bit PNGs as uint16)."""
    return cv2.imdecode(np.frombuffer(stored(root, row, column), np.uint8), cv2.IMREAD_UNCHANGED)


def test_frame_decodes_what_the_frame_shards_hold(tiny_dataset):
    rows = pq.read_table(tiny_dataset / "frames.parquet").to_pylist()[::7]
    with FrameReader(tiny_dataset) as reader:
        for row in rows:
            frame = reader.frame(row)
            assert frame.record == json.loads(stored(tiny_dataset, row, "json")) and frame.key == row["key"]
            np.testing.assert_array_equal(frame.rgb, opencv(tiny_dataset, row, "rgb")[..., ::-1])  # OpenCV: BGR
            depth_mm = opencv(tiny_dataset, row, "depth")
            assert depth_mm.dtype == np.uint16 and depth_mm.max() > 255
            assert frame.depth.dtype == np.float64
            np.testing.assert_array_equal(frame.depth, depth_mm.astype(np.float64) * frame.record["depth_scale"])
            np.testing.assert_array_equal(frame.inst, opencv(tiny_dataset, row, "inst"))
            depth_bytes = stored(tiny_dataset, row, "depth")
            assert reader.read(row, "depth") == depth_bytes == read_field(tiny_dataset, row, "depth")
        only = reader.frame(rows[0], fields=("rgb",), float_dtype=np.float32)
        assert only.depth is None and only.inst is None and only.rgb.shape == (48, 48, 3)
        assert reader.frame(rows[0], float_dtype=np.float32).depth.dtype == np.float32


def test_pair_decodes_what_the_pair_shards_hold(tiny_pairs):
    rows = pq.read_table(tiny_pairs / "pairs.parquet").to_pylist()[::5]
    with FrameReader(tiny_pairs) as reader:
        for row in rows:
            src, tgt, record = reader.pair(row)
            assert record == json.loads(stored(tiny_pairs, row, "json")) and record["pair_id"] == row["pair_id"]
            for side, frame in (("src", src), ("tgt", tgt)):
                assert frame.key == record[f"{side}_key"] == row[f"{side}_key"]
                assert frame.record == {"scene": record["scene"], "video": record["video"], "t": record[f"{side}_t"],
                                        "K": record[f"K_{side}"], "cam2world": record[f"{side}_cam2world"],
                                        "depth_scale": 0.001}
                np.testing.assert_array_equal(frame.rgb, opencv(tiny_pairs, row, side)[..., ::-1])
                np.testing.assert_array_equal(frame.depth, opencv(tiny_pairs, row, f"{side}_depth") * 0.001)
                np.testing.assert_array_equal(frame.inst, opencv(tiny_pairs, row, f"{side}_inst"))


def test_a_damaged_field_is_a_dataset_error_naming_the_shard_and_the_key(tiny_dataset, tiny_pairs, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    row = pq.read_table(data / "frames.parquet").to_pylist()[30]
    tar = data / row["shard"]
    raw = bytearray(tar.read_bytes())
    raw[row["depth_offset"]:row["depth_offset"] + row["depth_size"]] = bytes(row["depth_size"])
    tar.write_bytes(bytes(raw))
    with FrameReader(data) as reader:
        with pytest.raises(DatasetError, match=f"^{re.escape(str(tar))}: frame {row['key']}: bad depth field"):
            reader.frame(row)
        assert reader.frame(row, fields=("rgb", "inst")).rgb is not None  # the other fields still read
    pairs = shutil.copytree(tiny_pairs, tmp_path / "p")
    row = pq.read_table(pairs / "pairs.parquet").to_pylist()[3]
    tar = pairs / row["shard"]
    raw = bytearray(tar.read_bytes())
    raw[row["json_offset"]:row["json_offset"] + row["json_size"]] = b"[" * row["json_size"]
    tar.write_bytes(bytes(raw))
    with FrameReader(pairs) as reader:
        with pytest.raises(DatasetError, match=f"^{re.escape(str(tar))}: pair {row['key']}: bad json field"):
            reader.pair(row)
    tar.write_bytes(bytes(raw[:row["src_offset"] + 10]))  # cut short inside the pair's source image
    with FrameReader(pairs) as reader:
        with pytest.raises(DatasetError, match=f"^{re.escape(str(tar))}: truncated reading {row['src_size']} bytes"):
            reader.read(row, "src")


def _rewrite_record(root, row, edit):
    """Rewrite the json member of ``row``'s sample in place (same length, padded with spaces)."""
    tar = root / row["shard"]
    raw = bytearray(tar.read_bytes())
    record = json.loads(bytes(raw[row["json_offset"]:row["json_offset"] + row["json_size"]]))
    edit(record)
    text = json.dumps(record, separators=(",", ":")).encode()
    assert len(text) <= row["json_size"]
    raw[row["json_offset"]:row["json_offset"] + row["json_size"]] = text.ljust(row["json_size"])
    tar.write_bytes(bytes(raw))
    return tar


def test_a_record_missing_what_the_reader_needs_is_named_not_a_traceback(tiny_dataset, tiny_pairs, tmp_path):
    pairs = shutil.copytree(tiny_pairs, tmp_path / "p")
    row = pq.read_table(pairs / "pairs.parquet").to_pylist()[0]
    tar = _rewrite_record(pairs, row, lambda r: r.pop("src_key"))
    with FrameReader(pairs) as reader:
        with pytest.raises(DatasetError, match=f"^{re.escape(str(tar))}: pair {row['key']}: bad json field .*src_key"):
            reader.pair(row)
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    row = pq.read_table(data / "frames.parquet").to_pylist()[0]
    tar = _rewrite_record(data, row, lambda r: r.pop("depth_scale"))
    with FrameReader(data) as reader:
        with pytest.raises(DatasetError, match=f"^{re.escape(str(tar))}: frame {row['key']}: bad json field .*depth_scale"):
            reader.frame(row)
        assert reader.frame(row, fields=("rgb",)).depth is None  # not asked for depth: its scale is not needed


def test_each_side_of_a_pair_across_videos_holds_its_own_frames_ids(tiny_dataset, tmp_path):
    from nrc_data.datasets.shard import ShardConfig, shard

    shard(tiny_dataset, tmp_path / "p", ShardConfig(pairing="nearest", pairs_per_frame=3, split=(("train", 1.0),)))
    frames = {r["key"]: r for r in pq.read_table(tiny_dataset / "frames.parquet").to_pylist()}
    rows = pq.read_table(tmp_path / "p/pairs.parquet").to_pylist()
    across = [r for r in rows if frames[r["src_key"]]["video"] != frames[r["tgt_key"]]["video"]]
    assert across  # a nearest pairing pairs views of a scene's other videos
    with FrameReader(tmp_path / "p") as reader:
        for row in across[:5]:
            src, tgt, _ = reader.pair(row, fields=("rgb",))
            for side in (src, tgt):  # was: the source took the record's video, the target's
                assert [side.record[k] for k in ("scene", "video", "t")] == \
                    [frames[side.key][k] for k in ("scene", "video", "t")]

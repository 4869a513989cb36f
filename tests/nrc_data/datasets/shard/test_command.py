"""The sharder as a whole (datasets/shard/command.py): pair datasets that follow the contract,
splits disjoint by scene, the fields the frames have."""

import json

import pyarrow.parquet as pq
import webdataset as wds
from click.testing import CliRunner
from conftest import pair_samples, write_frames

from cli.data import main
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.geometry.camera import pose_from_heading


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_pairs_follow_the_contract_and_splits_are_disjoint_by_scene(tiny_pairs):
    manifest = json.loads((tiny_pairs / "manifest.json").read_text())
    assert manifest["kind"] == "pairs" and manifest["config"]["window"] == 5
    splits = manifest["splits"]
    assert sorted(sum(splits.values(), [])) == [0, 1, 2]
    assert all(len(v) == 1 for v in splits.values())
    total = 0
    for name, scenes in splits.items():
        for s in pair_samples(tiny_pairs, name):
            record = json.loads(s["json"])
            assert record["scene"] in scenes and record["split"] == name
            assert s["__key__"] == f"p{record['pair_id']:09d}"
            assert {"src.jpg", "tgt.jpg", "src_depth.png", "tgt_depth.png", "src_inst.png", "tgt_inst.png"} <= set(s)
            assert record["src_t"] != record["tgt_t"] and abs(record["src_t"] - record["tgt_t"]) < 5
            total += 1
    assert total == manifest["counts"]["pairs"] == pq.read_table(tiny_pairs / "pairs.parquet").num_rows


def test_frames_without_depth_shard_without_covisibility(tmp_path):
    poses = [pose_from_heading([0.25 * i, 1.5, 0], 30.0 * i) for i in range(6)]
    data = write_frames(tmp_path / "d", poses, depth=False)
    result = run("shard", data, "--out", tmp_path / "p", "--window", 3, "--min-covisibility", 0.5, "--split", "train=1")
    assert result.exit_code == 2 and "needs depth" in result.output
    manifest = shard(data, tmp_path / "q", ShardConfig(window=3, split=(("train", 1.0),)))
    assert manifest["config"]["fields"] == ["rgb", "inst"]
    record = json.loads(next(iter(wds.WebDataset(str(tmp_path / "q/train/pairs-000000.tar"), shardshuffle=False)))["json"])
    assert record["covisibility"] is None

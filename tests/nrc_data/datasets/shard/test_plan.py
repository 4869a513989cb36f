"""The pair plan (datasets/shard/plan.py): candidates with their known angles and baselines, the
filters keeping exactly what they say, shards that mix videos and scenes."""

import json

import pyarrow.parquet as pq
import pytest
import webdataset as wds
from click.testing import CliRunner
from conftest import write_frames

from cli.data import main
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.geometry.camera import pose_from_heading


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_shards_mix_videos_and_scenes(tiny_pairs):
    for tar in (tiny_pairs / "train").glob("*.tar"):
        videos = {json.loads(s["json"])["video"] for s in wds.WebDataset(str(tar), shardshuffle=False)}
        assert len(videos) > 1


def test_angle_and_covisibility_filters_keep_exactly_what_they_say(tiny_dataset, tmp_path):
    manifest = shard(tiny_dataset, tmp_path / "all", ShardConfig(window=5, pairs_per_window=3, seed=1))
    kept = shard(tiny_dataset, tmp_path / "f", ShardConfig(window=5, pairs_per_window=3, seed=1, max_angle=30,
                                                           min_covisibility=0.6))
    everything = pq.read_table(tmp_path / "all/pairs.parquet").to_pylist()
    filtered = pq.read_table(tmp_path / "f/pairs.parquet").to_pylist()
    expected = {(r["src_key"], r["tgt_key"]) for r in everything if r["angle_deg"] <= 30 and r["covisibility"] >= 0.6}
    assert {(r["src_key"], r["tgt_key"]) for r in filtered} == expected
    assert 0 < kept["counts"]["pairs"] < manifest["counts"]["pairs"]
    assert kept["counts"]["after_angle_filter"] < kept["counts"]["candidates"]


def test_hand_made_poses_give_the_known_angles_and_baselines(tmp_path):
    poses = [pose_from_heading([0.25 * i, 1.5, 0], 0.0 if i % 2 == 0 else 45.0) for i in range(6)]
    data = write_frames(tmp_path / "d", poses)
    shard(data, tmp_path / "p", ShardConfig(window=2, split=(("train", 1.0),)))
    rows = pq.read_table(tmp_path / "p/pairs.parquet").to_pylist()
    assert len(rows) == 5
    for r in rows:
        assert r["angle_deg"] == pytest.approx(45.0, abs=1e-4)
        assert r["baseline_m"] == pytest.approx(0.25, abs=1e-5)
    result = run("shard", data, "--out", tmp_path / "q", "--window", 2, "--max-angle", 40, "--split", "train=1")
    assert result.exit_code == 2 and "leave no pairs" in result.output

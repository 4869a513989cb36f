"""The pair plan (datasets/shard/plan.py): candidates with their known angles and baselines, the
nearest pairing against a pose-by-pose ranking, the frame step, the filters keeping exactly
what they say, shards that mix videos and scenes."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds
from click.testing import CliRunner
from conftest import brute_force_nearest, sphere_views, write_frames

from cli.data import main
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.datasets.verify import verify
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


def test_nearest_pairs_each_unordered_view_with_its_nearest_views(tmp_path):
    poses = sphere_views(12, seed=2)
    data = write_frames(tmp_path / "d", poses)  # one "video" of views in no order
    manifest = shard(data, tmp_path / "p", ShardConfig(pairing="nearest", pairs_per_frame=2, split=(("train", 1.0),)))
    rows = pq.read_table(tmp_path / "p/pairs.parquet").to_pylist()
    assert sorted((r["src_t"], r["tgt_t"]) for r in rows) == sorted(brute_force_nearest(poses, 2))
    config = manifest["config"]
    assert config["pairing"] == "nearest" and config["pairs_per_frame"] == 2 and "window" not in config
    assert manifest["counts"]["candidates"] == 12 * 11 and manifest["counts"]["nearest"] == 24
    assert verify(tmp_path / "p").problems == []


def test_nearest_pairs_cross_videos_of_a_scene_every_frame_a_target_once(tiny_dataset, tmp_path):
    shard(tiny_dataset, tmp_path / "p", ShardConfig(pairing="nearest", seed=3))
    rows = pq.read_table(tmp_path / "p/pairs.parquet").to_pylist()
    frames = pq.read_table(tiny_dataset / "frames.parquet").to_pylist()
    assert sorted(r["tgt_key"] for r in rows) == sorted(f["key"] for f in frames)
    assert all(r["src_key"][:7] == r["tgt_key"][:7] == f"s{r['scene']:06d}" for r in rows)  # the same scene
    assert any(r["src_key"][:11] != r["tgt_key"][:11] for r in rows)  # from the scene's other video
    expected = []
    for scene in range(3):
        members = [f for f in frames if f["scene"] == scene]
        poses = np.array([f["cam2world"] for f in members], np.float64).reshape(-1, 4, 4)
        expected += [(members[s]["key"], members[t]["key"]) for s, t in brute_force_nearest(poses, 1)]
    assert sorted((r["src_key"], r["tgt_key"]) for r in rows) == sorted(expected)
    assert verify(tmp_path / "p").problems == []


def test_the_covisibility_filter_keeps_each_targets_first_views_that_pass(tiny_dataset, tmp_path):
    # The four nearest views of each target with their co-visibility, unfiltered; then the filter:
    # each target keeps the first of its four, in rank order, that see at least 0.6 of it.
    shard(tiny_dataset, tmp_path / "all", ShardConfig(pairing="nearest", pairs_per_frame=4, seed=3))
    kept = shard(tiny_dataset, tmp_path / "f", ShardConfig(pairing="nearest", min_covisibility=0.6, seed=3))
    ranked = sorted(pq.read_table(tmp_path / "all/pairs.parquet").to_pylist(),
                    key=lambda r: (r["tgt_key"], r["angle_deg"], r["baseline_m"], r["src_key"]))
    expected = {}
    for r in ranked:
        if r["covisibility"] >= 0.6:
            expected.setdefault(r["tgt_key"], r["src_key"])
    rows = pq.read_table(tmp_path / "f/pairs.parquet").to_pylist()
    assert {r["tgt_key"]: r["src_key"] for r in rows} == expected and len(rows) == len(expected)
    counts = kept["counts"]
    assert counts["shortlisted"] == 4 * 72 > counts["after_covisibility_filter"] >= counts["nearest"] == len(rows)


def test_a_frame_step_keeps_every_nth_frame_of_each_video(tiny_dataset, tmp_path):
    manifest = shard(tiny_dataset, tmp_path / "w", ShardConfig(window=3, pairs_per_window=2, frame_step=2, seed=1))
    rows = pq.read_table(tmp_path / "w/pairs.parquet").to_pylist()
    assert all(r["src_t"] % 2 == 0 and r["tgt_t"] % 2 == 0 for r in rows)
    assert max(abs(r["src_t"] - r["tgt_t"]) for r in rows) == 4  # a window of 3 kept frames
    assert manifest["config"]["frame_step"] == 2 and verify(tmp_path / "w").problems == []
    shard(tiny_dataset, tmp_path / "n", ShardConfig(pairing="nearest", frame_step=3))
    rows = pq.read_table(tmp_path / "n/pairs.parquet").to_pylist()
    assert all(r["src_t"] % 3 == 0 and r["tgt_t"] % 3 == 0 for r in rows) and len(rows) == 3 * 2 * 4


def test_the_baseline_filter_keeps_exactly_the_pairs_that_far_apart(tiny_dataset, tmp_path):
    everything = shard(tiny_dataset, tmp_path / "all", ShardConfig(window=5, pairs_per_window=3, seed=1))
    kept = shard(tiny_dataset, tmp_path / "f", ShardConfig(window=5, pairs_per_window=3, seed=1, min_baseline=0.2))
    all_rows = pq.read_table(tmp_path / "all/pairs.parquet").to_pylist()
    expected = {(r["src_key"], r["tgt_key"]) for r in all_rows if r["baseline_m"] >= 0.2}
    rows = pq.read_table(tmp_path / "f/pairs.parquet").to_pylist()
    assert {(r["src_key"], r["tgt_key"]) for r in rows} == expected
    assert 0 < len(rows) < len(all_rows) and any(r["baseline_m"] == 0 for r in all_rows)  # pure rotations dropped
    assert kept["counts"]["after_baseline_filter"] == len(rows) and kept["config"]["min_baseline"] == 0.2
    # The settings added since schema 1 are recorded only when they are not their defaults.
    assert not {"pairing", "pairs_per_frame", "frame_step", "min_baseline"} & set(everything["config"])
    assert not {"after_baseline_filter", "shortlisted", "nearest"} & set(everything["counts"])

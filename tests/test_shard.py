"""nrc-data shard / verify / stats / preview on pair datasets, as a user runs them."""

import json
import pickle
import shutil
import signal

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds
from click.testing import CliRunner
from conftest import refused_while_another_runs, resign_shard, start_paused_run, tree_bytes, write_frames

from cli.data import main
from nrc_data.contract.codecs import decode_png16, decode_rgb
from nrc_data.contract.manifest import load_manifest
from nrc_data.contract.reader import read_field
from nrc_data.contract.records import camera_json
from nrc_data.datasets.preview import warp_source_to_target
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.datasets.shard.index import FrameIndex
from nrc_data.datasets.shard.write import write_shards
from nrc_data.geometry.camera import pose_from_heading

TINY_ARGS = ["--window", 5, "--pairs-per-window", 2, "--pairs-per-shard", 10, "--seed", 3,
             "--split", "train=0.34,val=0.33,test=0.33"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def samples(root, split):
    out = []
    for tar in sorted((root / split).glob("*.tar")):
        out += list(wds.WebDataset(str(tar), shardshuffle=False))
    return out


def test_pairs_follow_the_contract_and_splits_are_disjoint_by_scene(tiny_pairs):
    manifest = json.loads((tiny_pairs / "manifest.json").read_text())
    assert manifest["kind"] == "pairs" and manifest["config"]["window"] == 5
    splits = manifest["splits"]
    assert sorted(sum(splits.values(), [])) == [0, 1, 2]
    assert all(len(v) == 1 for v in splits.values())
    total = 0
    for name, scenes in splits.items():
        for s in samples(tiny_pairs, name):
            record = json.loads(s["json"])
            assert record["scene"] in scenes and record["split"] == name
            assert s["__key__"] == f"p{record['pair_id']:09d}"
            assert {"src.jpg", "tgt.jpg", "src_depth.png", "tgt_depth.png", "src_inst.png", "tgt_inst.png"} <= set(s)
            assert record["src_t"] != record["tgt_t"] and abs(record["src_t"] - record["tgt_t"]) < 5
            total += 1
    assert total == manifest["counts"]["pairs"] == pq.read_table(tiny_pairs / "pairs.parquet").num_rows


def test_image_bytes_and_poses_are_copied_from_the_frames_exactly(tiny_dataset, tiny_pairs):
    frames = {r["key"]: r for r in pq.read_table(tiny_dataset / "frames.parquet").to_pylist()}
    for s in samples(tiny_pairs, "train")[:15]:
        record = json.loads(s["json"])
        for side in ("src", "tgt"):
            row = frames[record[f"{side}_key"]]
            assert s[f"{side}.jpg"] == read_field(tiny_dataset, row, "rgb")
            assert s[f"{side}_depth.png"] == read_field(tiny_dataset, row, "depth")
            assert s[f"{side}_inst.png"] == read_field(tiny_dataset, row, "inst")
            frame_record = json.loads(read_field(tiny_dataset, row, "json"))
            assert record[f"{side}_cam2world"] == frame_record["cam2world"]
            assert record[f"K_{side}"] == frame_record["K"]


def test_camera_json_cuts_out_exactly_what_a_json_parser_reads(tiny_dataset):
    rows = pq.read_table(tiny_dataset / "frames.parquet").slice(0, 5).to_pylist()
    for row in rows:
        raw = read_field(tiny_dataset, row, "json")
        record = json.loads(raw)
        k, pose = camera_json(raw)
        assert json.loads(k) == record["K"] and json.loads(pose) == record["cam2world"]
        # Laid out by another writer (spaces, other key order) or with a second "K": parsed.
        for other in (json.dumps(record, indent=2).encode(),
                      json.dumps({"extra": {"K": [[0]]}, **record}, separators=(",", ":")).encode()):
            k, pose = camera_json(other)
            assert json.loads(k) == record["K"] and json.loads(pose) == record["cam2world"]
        for bad in (float("nan"), float("inf")):  # strict JSON readers (the loader's) refuse these
            record["K"][0][0] = bad
            for layout in ({"separators": (",", ":")}, {"indent": 1}):
                with pytest.raises(ValueError, match="non-finite"):
                    camera_json(json.dumps(record, **layout).encode())


def test_the_source_warped_by_target_depth_looks_like_the_target(tiny_pairs):
    errors = []
    for s in samples(tiny_pairs, "train")[:20]:
        record = json.loads(s["json"])
        src, tgt = decode_rgb(s["src.jpg"]).astype(np.float32), decode_rgb(s["tgt.jpg"]).astype(np.float32)
        depth = decode_png16(s["tgt_depth.png"]) * 0.001
        warped, mask = warp_source_to_target(src, depth, record["K_src"], record["src_cam2world"],
                                             record["K_tgt"], record["tgt_cam2world"])
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # away from edges
        if inner.sum() > 100:
            errors.append(np.abs(warped - tgt)[inner].mean())
    assert errors and np.median(errors) < 12  # of 255: the same surfaces, lit the same way


def test_shards_mix_videos_and_scenes(tiny_pairs):
    for tar in (tiny_pairs / "train").glob("*.tar"):
        videos = {json.loads(s["json"])["video"] for s in wds.WebDataset(str(tar), shardshuffle=False)}
        assert len(videos) > 1


def test_output_bytes_do_not_depend_on_workers(tiny_dataset, tiny_pairs, tmp_path):
    result = run("shard", tiny_dataset, "--out", tmp_path / "p", *TINY_ARGS, "--workers", 2, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "p") == tree_bytes(tiny_pairs)


def test_a_write_job_carries_its_own_pairs_not_the_whole_plan(tiny_dataset, tiny_pairs, tmp_path):
    # A job's arguments are pickled to its worker: a slice of the plan would take all its buffers
    # along, so that every job grew with the dataset.
    ordered = pq.read_table(tiny_pairs / "parts/plan.parquet")
    index = FrameIndex.load(tiny_dataset, load_manifest(tiny_dataset))
    sizes = []

    class Recording:
        def map(self, fn, jobs, on_result):
            for job in jobs:
                sizes.append(len(pickle.dumps(job[3])))
                on_result(fn(*job))

    write_shards(tiny_dataset, tmp_path / "p", ordered, index, ["rgb"], Recording())
    assert len(sizes) == len(set(ordered.column("shard").to_pylist())) > 3
    assert max(sizes) < len(pickle.dumps(ordered)) / 2


def test_interrupted_runs_resume_to_the_same_bytes(tiny_dataset, tiny_pairs, tmp_path):
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    # Killed while writing: two shards gone (one left as a temp file), no manifest.
    (out / "train/pairs-000001.tar").rename(out / "train/.pairs-000001.tar.tmp")
    (out / "test/pairs-000000.tar").unlink()
    (out / "manifest.json").unlink()
    result = run("shard", tiny_dataset, "--out", out, *TINY_ARGS, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(out) == tree_bytes(tiny_pairs)
    # Killed while measuring: the plan and some co-visibility caches missing.
    shutil.rmtree(out)
    out = shutil.copytree(tiny_pairs, tmp_path / "q")
    (out / "parts/plan.parquet").unlink()
    (out / "parts/covisibility/scene-000001.npy").unlink()
    for tar in out.glob("*/*.tar"):
        tar.unlink()
    assert run("shard", tiny_dataset, "--out", out, *TINY_ARGS, "--no-progress").exit_code == 0
    assert tree_bytes(out) == tree_bytes(tiny_pairs)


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


@pytest.mark.parametrize("args,message", [
    (["--window", 100], "longer than every video"),
    (["--window", 1], "--window must be at least 2"),
    (["--fields", "rgb,normals"], "unknown field 'normals'"),
    (["--fields", "depth"], "must include rgb"),
    (["--max-angle", 200], "--max-angle"),
    (["--split", "train=0.5,val=0.2"], "sum to 1"),
    (["--pairs-per-window", 0], "--pairs-per-window"),
    (["--seed", -1], "--seed must be at least 0"),  # numpy's message named no option
])
def test_bad_arguments_get_one_line_and_a_nonzero_exit(tiny_dataset, tmp_path, args, message):
    result = run("shard", tiny_dataset, "--out", tmp_path / "p", *args)
    assert result.exit_code == 2 and message in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_a_damaged_frame_index_is_named(tiny_dataset, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    index = bytearray((data / "frames.parquet").read_bytes())
    index[len(index) // 2] ^= 0x10
    (data / "frames.parquet").write_bytes(bytes(index))
    result = run("shard", data, "--out", tmp_path / "p")
    assert result.exit_code == 2 and "frames.parquet: sha256 differs" in result.output


def test_a_damaged_depth_map_is_named_by_its_shard_and_frame(tiny_dataset, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    row = next(r for r in pq.read_table(data / "frames.parquet").to_pylist() if r["key"] == "s000001_v00_t0004")
    tar = data / row["shard"]
    raw = bytearray(tar.read_bytes())
    raw[row["depth_offset"]:row["depth_offset"] + row["depth_size"]] = bytes(row["depth_size"])
    tar.write_bytes(bytes(raw))
    resign_shard(data, row["shard"])  # past shard's frame check: the measure step meets it
    result = run("shard", data, "--out", tmp_path / "p", "--window", 5, "--pairs-per-window", 5, "--no-progress")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert f"{tar}: frame s000001_v00_t0004: bad depth" in result.output


def test_bad_sources_are_refused(tiny_pairs, tmp_path):
    result = run("shard", tmp_path / "missing", "--out", tmp_path / "p")
    assert result.exit_code == 2 and "no such dataset" in result.output
    result = run("shard", tiny_pairs, "--out", tmp_path / "p")
    assert result.exit_code == 2 and "expected a frames dataset" in result.output


def test_frames_without_depth_shard_without_covisibility(tmp_path):
    poses = [pose_from_heading([0.25 * i, 1.5, 0], 30.0 * i) for i in range(6)]
    data = write_frames(tmp_path / "d", poses, depth=False)
    result = run("shard", data, "--out", tmp_path / "p", "--window", 3, "--min-covisibility", 0.5, "--split", "train=1")
    assert result.exit_code == 2 and "needs depth" in result.output
    manifest = shard(data, tmp_path / "q", ShardConfig(window=3, split=(("train", 1.0),)))
    assert manifest["config"]["fields"] == ["rgb", "inst"]
    record = json.loads(next(iter(wds.WebDataset(str(tmp_path / "q/train/pairs-000000.tar"), shardshuffle=False)))["json"])
    assert record["covisibility"] is None


def test_an_out_with_other_arguments_is_refused(tiny_dataset, tiny_pairs, tmp_path):
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    result = run("shard", tiny_dataset, "--out", out, "--window", 3)
    assert result.exit_code == 2 and "other arguments" in result.output


def test_verify_checks_pair_datasets(tiny_pairs, tmp_path):
    result = run("verify", tiny_pairs, "--decode")
    assert result.exit_code == 0 and "pairs" in result.output, result.output
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    tar = out / "val/pairs-000000.tar"
    data = bytearray(tar.read_bytes())
    data[700] ^= 0x20
    tar.write_bytes(bytes(data))
    result = run("verify", out)
    assert result.exit_code == 1 and "val/pairs-000000.tar: sha256 differs" in result.output


def test_stats_and_preview(tiny_pairs, tmp_path):
    result = run("stats", tiny_pairs)
    assert result.exit_code == 0, result.output
    assert "train" in result.output and "angle_deg:" in result.output and "covisibility:" in result.output
    result = run("preview", tiny_pairs, "--out", tmp_path / "sheet.png", "--n", 4)
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape[1] >= 2 * 3 * 48 and sheet.shape[0] >= 2 * 48
    assert run("preview", tiny_pairs, "--out", tmp_path / "x.png", "--split", "nope").exit_code == 2


def test_histograms_count_values_on_a_threshold_in_the_bin_that_ends_there():
    from nrc_data.datasets.stats import _histogram

    hist = _histogram(np.array([0.0, 0.0, 10.0, 10.5, 30.0, 30.0, 35.0]), np.arange(0, 50, 10))
    assert hist == [(0.0, 10.0, 3), (10.0, 20.0, 1), (20.0, 30.0, 2), (30.0, 40.0, 1)]


def test_an_out_left_by_a_failed_run_can_be_reused(tiny_dataset, tmp_path):
    out = tmp_path / "p"
    assert run("shard", tiny_dataset, "--out", out, "--window", 100).exit_code == 2  # fails before planning
    result = run("shard", tiny_dataset, "--out", out, "--window", 5, "--split", "train=1", "--no-progress")
    assert result.exit_code == 0, result.output


def test_stats_and_bench_loader_refuse_what_is_not_a_dataset(tiny_dataset, tmp_path):
    result = run("stats", tmp_path / "nope")
    assert result.exit_code == 2 and "no such dataset" in result.output
    result = run("bench-loader", tiny_dataset, "--batches", 1, "--no-progress")
    assert result.exit_code == 2 and "expected a pairs dataset" in result.output


@pytest.mark.parametrize("args,message", [(["--rounds", "0"], "rounds must be at least 1"),
                                          (["--batches", "0"], "batches and rounds must be at least 1"),
                                          (["--workers", "one"], "--workers must be worker counts")])
def test_bench_loader_refuses_bad_options_in_one_line(tiny_pairs, args, message):
    result = run("bench-loader", tiny_pairs, *args, "--no-progress")
    assert result.exit_code == 2 and message in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_bench_loader_prints_one_json_line_of_its_figures(tiny_pairs):
    result = run("bench-loader", tiny_pairs, "--batches", 2, "--batch-size", 2, "--rounds", 1, "--workers", "0",
                 "--no-progress")
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output.strip().splitlines()[-1])
    for name in ("decode_limit_pairs_per_s", "decode_into_batches_pairs_per_s", "main_convert_pairs_per_s",
                 "main_convert_pairs_per_s_compact", "pairs_per_s_1_worker_compact"):
        assert figures[name] > 0, name
    assert figures["pairs_per_s"]["0"] > 0
    assert figures["ratio_vs_decode_limit"] > 0


def test_a_second_shard_on_the_same_out_is_refused_and_the_first_finishes_intact(tiny_dataset, tiny_pairs, tmp_path):
    out = tmp_path / "p"
    line = refused_while_another_runs(run, "nrc_data.datasets.shard.write:write_pair_shard", tmp_path / "gate",
                                      ["shard", tiny_dataset, "--out", out, *TINY_ARGS, "--no-progress"],
                                      ["shard", tiny_dataset, "--out", out, "--window", 3, "--no-progress"])
    assert str(out) in line and "in use by another run" in line and "nrc-data shard" in line
    assert run("verify", out).exit_code == 0
    assert tree_bytes(out) == tree_bytes(tiny_pairs)


def test_a_killed_shard_resumes_at_once_to_the_same_bytes(tiny_dataset, tiny_pairs, tmp_path):
    out = tmp_path / "p"
    first = start_paused_run("nrc_data.datasets.shard.write:write_pair_shard", tmp_path / "never", "shard", tiny_dataset, "--out", out,
                             *TINY_ARGS, "--no-progress")
    first.send_signal(signal.SIGKILL)  # mid-run, holding the lock, plan and co-visibility written
    assert first.wait() == -signal.SIGKILL
    result = run("shard", tiny_dataset, "--out", out, *TINY_ARGS, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(out) == tree_bytes(tiny_pairs)


def test_a_damaged_frame_shard_is_refused_naming_it_before_any_pair_is_made(tiny_dataset, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    row = pq.read_table(data / "frames.parquet").to_pylist()[30]  # a frame of scene 1
    tar = data / row["shard"]
    damaged = bytearray(tar.read_bytes())
    damaged[row["rgb_offset"] + row["rgb_size"] // 2] ^= 0x04  # inside a JPEG: it would still decode
    tar.write_bytes(bytes(damaged))
    result = run("shard", data, "--out", tmp_path / "p", *TINY_ARGS, "--no-progress")
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert f"{tar}: sha256 differs" in lines[0]
    assert not list((tmp_path / "p").glob("*/*.tar")) and not (tmp_path / "p/parts/covisibility").exists()


@pytest.mark.parametrize("path,value", [
    (("counts", "train"), 99), (("counts", "pairs"), 45), (("counts", "after_covisibility_filter"), 99),
    (("splits", "train"), [0, 1]), (("config", "window"), 2), (("config", "max_angle"), 1.0),
    (("config", "min_covisibility"), 0.99), (("config", "fields"), ["rgb"]),
])
def test_verify_checks_the_pair_manifest_figures_against_the_data_and_stats_prints_the_data(tiny_pairs, tmp_path, path, value):
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    manifest = json.loads((out / "manifest.json").read_text())
    truth = {name: manifest["counts"][name] for name in ("pairs", *manifest["splits"])}
    node = manifest
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    (out / "manifest.json").write_text(json.dumps(manifest))
    result = run("verify", out)
    assert result.exit_code == 1, result.output
    assert f"{out / 'manifest.json'}: {'.'.join(path)}" in result.output
    result = run("stats", out)
    assert result.exit_code == 0, result.output
    assert f"pairs {truth['pairs']} " in result.output
    for name in manifest["splits"]:
        assert f"{name:<6} {truth[name]:>9} pairs" in result.output


def test_preview_names_the_shard_and_pair_of_a_broken_record(tiny_pairs, tmp_path):
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    row = pq.read_table(out / "pairs.parquet").to_pylist()[0]
    tar = out / row["shard"]
    data = bytearray(tar.read_bytes())
    data[row["json_offset"]:row["json_offset"] + row["json_size"]] = b"{" * row["json_size"]
    tar.write_bytes(bytes(data))
    result = run("preview", out, "--out", tmp_path / "sheet.png", "--split", row["split"])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert f"{tar}: pair {row['key']}" in lines[0]


@pytest.mark.parametrize("name,magic", [("sheet.jpg", b"\xff\xd8"), ("sheet.jpeg", b"\xff\xd8"), ("sheet.png", b"\x89PNG")])
def test_preview_encodes_by_the_extension(tiny_pairs, tmp_path, name, magic):
    result = run("preview", tiny_pairs, "--out", tmp_path / name, "--n", 2)
    assert result.exit_code == 0, result.output
    assert (tmp_path / name).read_bytes().startswith(magic)  # a .jpg held PNG bytes


@pytest.mark.parametrize("name", ["sheet.gif", "sheet"])
def test_preview_refuses_an_extension_it_cannot_write(tiny_pairs, tmp_path, name):
    result = run("preview", tiny_pairs, "--out", tmp_path / name, "--n", 2)
    assert result.exit_code == 2 and "--out" in result.output and ".png" in result.output
    assert not (tmp_path / name).exists()


@pytest.mark.parametrize("scale", [1.5, 1e300])  # a scaled rotation; one that overflows float32 (numpy warned)
def test_a_frame_pose_that_is_not_rigid_is_named_by_verify_and_refused_by_shard(tmp_path, scale):
    poses = [pose_from_heading([0.25 * i, 1.5, 0], 30.0 * i) for i in range(6)]
    poses[2][:3, :3] *= scale
    data = write_frames(tmp_path / "d", poses)
    result = run("verify", data)
    assert result.exit_code == 1 and "s000000_v00_t0002" in result.output and "Warning" not in result.output, result.output
    result = run("shard", data, "--out", tmp_path / "p", "--window", 3, "--split", "train=1", "--no-progress")
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert "frames.parquet: frame s000000_v00_t0002" in lines[0] and "not a rigid transform" in lines[0]

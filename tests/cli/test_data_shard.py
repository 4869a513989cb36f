"""nrc-data shard as a user runs it: bytes that do not depend on workers or executor, resume after
a kill or an interruption, one-line errors naming the file, frame or option, one run at a time
on an output directory."""

import json
import shutil
import signal
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import (SHARD_ARGS, refused_while_another_runs, resign_shard, start_paused_run, tree_bytes,
                      write_frames, write_named_scenes)

from cli.data import main
from nrc_data.geometry.camera import pose_from_heading


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_output_bytes_do_not_depend_on_workers(tiny_dataset, tiny_pairs, tmp_path):
    result = run("shard", tiny_dataset, "--out", tmp_path / "p", *SHARD_ARGS, "--workers", 2, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "p") == tree_bytes(tiny_pairs)


def test_interrupted_runs_resume_to_the_same_bytes(tiny_dataset, tiny_pairs, tmp_path):
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    # Killed while writing: two shards gone (one left as a temp file), no manifest.
    (out / "train/pairs-000001.tar").rename(out / "train/.pairs-000001.tar.tmp")
    (out / "test/pairs-000000.tar").unlink()
    (out / "manifest.json").unlink()
    result = run("shard", tiny_dataset, "--out", out, *SHARD_ARGS, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(out) == tree_bytes(tiny_pairs)
    # Killed while measuring: the plan and some co-visibility caches missing.
    shutil.rmtree(out)
    out = shutil.copytree(tiny_pairs, tmp_path / "q")
    (out / "parts/plan.parquet").unlink()
    (out / "parts/covisibility/scene-000001.npy").unlink()
    for tar in out.glob("*/*.tar"):
        tar.unlink()
    assert run("shard", tiny_dataset, "--out", out, *SHARD_ARGS, "--no-progress").exit_code == 0
    assert tree_bytes(out) == tree_bytes(tiny_pairs)


@pytest.mark.parametrize("args,message", [
    (["--window", 100], "longer than every video"),
    (["--window", 1], "--window must be at least 2"),
    (["--fields", "rgb,normals"], "unknown field 'normals'"),
    (["--fields", "depth"], "must include rgb"),
    (["--max-angle", 200], "--max-angle"),
    (["--split", "train=0.5,val=0.2"], "sum to 1"),
    (["--pairs-per-window", 0], "--pairs-per-window"),
    (["--seed", -1], "--seed must be at least 0"),  # numpy's message named no option
    (["--pairing", "random"], "--pairing must be one of window, nearest, got 'random'"),
    (["--pairs-per-frame", 0], "--pairs-per-frame must be at least 1"),
    (["--frame-step", 0], "--frame-step must be at least 1"),
    (["--window", 5, "--frame-step", 4], "the longest has 3 frames at --frame-step 4"),
    (["--min-baseline", -0.1], "--min-baseline must be at least 0"),
    (["--min-baseline", 100, "--no-progress"], "; loosen --min-baseline"),  # the one filter given
    (["--min-baseline", 100, "--max-angle", 90, "--no-progress"], "; loosen --max-angle or --min-baseline"),
    # a setting the pairing does not read would be ignored
    (["--pairing", "nearest", "--window", 3], "--window applies to --pairing window only, not nearest"),
    (["--pairing", "nearest", "--stride", 2], "--stride applies to --pairing window only, not nearest"),
    (["--pairing", "nearest", "--pairs-per-window", 2], "--pairs-per-window applies to --pairing window only"),
    (["--pairs-per-frame", 3], "--pairs-per-frame applies to --pairing nearest only, not window"),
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


def test_an_out_with_other_arguments_is_refused(tiny_dataset, tiny_pairs, tmp_path):
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    result = run("shard", tiny_dataset, "--out", out, "--window", 3)
    assert result.exit_code == 2 and "other arguments" in result.output


def test_an_out_left_by_a_failed_run_can_be_reused(tiny_dataset, tmp_path):
    out = tmp_path / "p"
    assert run("shard", tiny_dataset, "--out", out, "--window", 100).exit_code == 2  # fails before planning
    result = run("shard", tiny_dataset, "--out", out, "--window", 5, "--split", "train=1", "--no-progress")
    assert result.exit_code == 0, result.output


def test_a_second_shard_on_the_same_out_is_refused_and_the_first_finishes_intact(tiny_dataset, tiny_pairs, tmp_path):
    out = tmp_path / "p"
    line = refused_while_another_runs(run, "nrc_data.datasets.shard.write:write_pair_shard", tmp_path / "gate",
                                      ["shard", tiny_dataset, "--out", out, *SHARD_ARGS, "--no-progress"],
                                      ["shard", tiny_dataset, "--out", out, "--window", 3, "--no-progress"])
    assert str(out) in line and "in use by another run" in line and "nrc-data shard" in line
    assert run("verify", out).exit_code == 0
    assert tree_bytes(out) == tree_bytes(tiny_pairs)


def test_a_killed_shard_resumes_at_once_to_the_same_bytes(tiny_dataset, tiny_pairs, tmp_path):
    out = tmp_path / "p"
    first = start_paused_run("nrc_data.datasets.shard.write:write_pair_shard", tmp_path / "never", "shard", tiny_dataset, "--out", out,
                             *SHARD_ARGS, "--no-progress")
    first.send_signal(signal.SIGKILL)  # mid-run, holding the lock, plan and co-visibility written
    assert first.wait() == -signal.SIGKILL
    result = run("shard", tiny_dataset, "--out", out, *SHARD_ARGS, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(out) == tree_bytes(tiny_pairs)


def test_a_damaged_frame_shard_is_refused_naming_it_before_any_pair_is_made(tiny_dataset, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    row = pq.read_table(data / "frames.parquet").to_pylist()[30]  # a frame of scene 1
    tar = data / row["shard"]
    damaged = bytearray(tar.read_bytes())
    damaged[row["rgb_offset"] + row["rgb_size"] // 2] ^= 0x04  # inside a JPEG: it would still decode
    tar.write_bytes(bytes(damaged))
    result = run("shard", data, "--out", tmp_path / "p", *SHARD_ARGS, "--no-progress")
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert f"{tar}: sha256 differs" in lines[0]
    assert not list((tmp_path / "p").glob("*/*.tar")) and not (tmp_path / "p/parts/covisibility").exists()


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


def test_a_task_error_is_the_same_one_line_error_as_local(tiny_dataset, ray_cluster, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    rows = [r for r in pq.read_table(data / "frames.parquet").to_pylist() if r["scene"] == 1]
    tar = data / rows[0]["shard"]
    raw = bytearray(tar.read_bytes())
    for r in rows:  # every depth map of scene 1 zeroed: its co-visibility job fails
        raw[r["depth_offset"]:r["depth_offset"] + r["depth_size"]] = bytes(r["depth_size"])
    tar.write_bytes(bytes(raw))
    resign_shard(data, rows[0]["shard"])  # past shard's frame check: the measure job meets it
    outputs = []
    for args in (["--executor", "local"], ["--executor", "local", "--workers", 2], ["--executor", "ray"]):
        result = run("shard", data, "--out", tmp_path / f"p{len(outputs)}", *SHARD_ARGS, *args, "--no-progress")
        assert result.exit_code == 2
        outputs.append(result.output)
    assert outputs[0] == outputs[1] == outputs[2] and len(outputs[0].strip().splitlines()) == 1
    assert f"{tar}: frame s000001_v" in outputs[0] and "bad depth" in outputs[0]


def scenes_of_splits(pairs) -> dict[str, str]:
    """scene source name -> split, from a pair dataset and its frames' manifest."""
    manifest = json.loads((pairs / "manifest.json").read_text())
    frames = json.loads((Path(manifest["source"]["path"]) / "manifest.json").read_text())
    return {frames["sources"][str(s)]["name"]: split for split, scenes in manifest["splits"].items() for s in scenes}


def test_imported_scenes_keep_their_splits_when_a_scene_is_added(tmp_path):
    names = ["bedroom", "kitchen", "office", "stairs", "study"]
    splits = []
    for i, scenes in enumerate((names, sorted(names + ["attic"]))):  # the attic comes first: every id moves
        data = write_named_scenes(tmp_path / f"d{i}", scenes)
        result = run("shard", data, "--out", tmp_path / f"p{i}", "--window", 2, "--split", "train=0.5,test=0.5",
                     "--seed", 1, "--no-progress")
        assert result.exit_code == 0, result.output
        assert run("verify", tmp_path / f"p{i}").exit_code == 0
        splits.append(scenes_of_splits(tmp_path / f"p{i}"))
    assert set(splits[0].values()) == {"train", "test"}
    assert {name: split for name, split in splits[1].items() if name != "attic"} == splits[0]


def test_a_split_without_a_scene_is_a_warning_by_default_and_an_error_when_given(tmp_path):
    data = write_named_scenes(tmp_path / "d", ["bedroom", "kitchen"])
    result = run("shard", data, "--out", tmp_path / "p", "--window", 2, "--no-progress")
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.output.splitlines() if "warning" in line]
    splits = json.loads((tmp_path / "p/manifest.json").read_text())["splits"]
    empty = [name for name in ("train", "val", "test") if not splits[name]]
    assert len(warnings) == 1 and empty, result.output
    assert warnings[0] == (f"nrc-data shard: warning: split {', '.join(empty)}: no scene of the 2 (3 splits need at "
                           "least 3 scenes; --split train=1 puts every scene in train); an error where --split is "
                           "given")
    seed = next(seed for seed in range(100) if len(set(split_of(data, seed).values())) == 1)
    hint = next(other for other in range(seed + 1, 200) if len(set(split_of(data, other).values())) == 2)
    empty = "train" if set(split_of(data, seed).values()) == {"test"} else "test"
    result = run("shard", data, "--out", tmp_path / "q", "--window", 2, "--split", "train=0.5,test=0.5",
                 "--seed", seed, "--no-progress")
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert lines[0].endswith(f"shard: error: --split: {empty}: no scene of the 2 (each falls in a split by its source "
                             f"name and --seed; --seed {hint} gives every split a scene)"), lines[0]
    assert not (tmp_path / "q").exists()


def split_of(data, seed):
    """scene name -> split as nrc-data shard --split train=0.5,test=0.5 --seed SEED puts it."""
    from nrc_data.geometry.pairs import split_of_name

    names = [s["name"] for s in json.loads((data / "manifest.json").read_text())["sources"].values()]
    return {name: split_of_name(name, {"train": 0.5, "test": 0.5}, seed) for name in names}


def test_a_nearest_pairing_verifies_and_shows_its_settings(tiny_dataset, tmp_path):
    out = tmp_path / "p"
    result = run("shard", tiny_dataset, "--out", out, "--pairing", "nearest", "--pairs-per-frame", 2, "--frame-step", 2,
                 "--min-baseline", 0.05, "--no-progress")
    assert result.exit_code == 0, result.output
    assert run("verify", out).exit_code == 0
    result = run("stats", out)
    assert result.exit_code == 0 and "(nearest 2 per frame, frame step 2, min baseline 0.05," in result.output


def test_a_scene_of_one_view_is_said_to_have_nothing_to_pair(tmp_path):
    data = write_frames(tmp_path / "d", [pose_from_heading([0.0, 1.5, 0.0], 0.0)])
    result = run("shard", data, "--out", tmp_path / "p", "--pairing", "nearest", "--split", "train=1", "--no-progress")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
    assert result.output.strip().endswith("shard: error: no pairs to draw: no scene has two views")


def test_a_split_whose_scenes_give_no_pair_is_a_warning_and_training_on_it_says_so(tmp_path):
    names = ["hall", "lobby"]
    data = write_named_scenes(tmp_path / "d", names, turning=["lobby"])  # the lobby's pairs have no baseline
    seed = next(seed for seed in range(100) if split_of(data, seed) == {"hall": "train", "lobby": "test"})
    result = run("shard", data, "--out", tmp_path / "p", "--window", 2, "--split", "train=0.5,test=0.5",
                 "--seed", seed, "--min-baseline", 0.05, "--no-progress")
    assert result.exit_code == 0, result.output
    assert ("nrc-data shard: warning: split test: its 1 scene(s) give no pair that passes the filters; training or "
            "evaluating on it will find none") in result.output
    from nrc_data.loading.shards import resolve_shards

    with pytest.raises(ValueError, match=r"split 'test' holds no pairs \(its 1 scene\(s\) gave none that passed"):
        resolve_shards(tmp_path / "p", "test")  # was "no shards in split 'test' (splits: train, test)"


def test_a_one_scene_import_in_val_is_told_to_shard_with_split_train_1_and_training_on_it_too(tmp_path):
    """A capture named fern falls in val (the default split, seed 0): train had 0 pairs, and
    neither the warning nor train's error suggested --split train=1."""
    from nrc_data.loading.shards import resolve_shards

    data = write_named_scenes(tmp_path / "d", ["fern"])
    result = run("shard", data, "--out", tmp_path / "p", "--window", 2, "--no-progress")
    assert result.exit_code == 0, result.output
    assert ("nrc-data shard: warning: split train, test: no scene of the 1 (3 splits need at least 3 scenes; --split "
            "train=1 puts every scene in train); an error where --split is given") in result.output
    with pytest.raises(ValueError, match=r"split 'train' holds no pairs \(no scene fell in it; .* nrc-data shard "
                                         r"--split train=1\)$"):
        resolve_shards(tmp_path / "p", "train")
    result = run("shard", data, "--out", tmp_path / "q", "--window", 2, "--split", "train=1", "--no-progress")
    assert result.exit_code == 0 and "warning" not in result.output, result.output
    assert resolve_shards(tmp_path / "q", "train")[1] == [3]

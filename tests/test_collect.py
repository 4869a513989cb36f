"""nrc-data collect / verify / merge / stats as a user runs them."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import TINY, refused_while_another_runs, tiny_config, tree_bytes

from cli.data import main
from nrc_data.datasets.merge import merge
from nrc_data.sources.collect import collect

ARGS = ["--scenes", str(TINY["scenes"]), "--videos-per-scene", str(TINY["videos_per_scene"]),
        "--actions", str(TINY["actions"]), "--seed", str(TINY["seed"]), "--resolution", str(TINY["resolution"])]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_collect_writes_the_frame_contract(tiny_dataset):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    assert manifest["kind"] == "frames" and manifest["counts"] == {"scenes": 3, "videos": 6, "frames": 72}
    assert [s["path"] for s in manifest["shards"]] == [f"frames/frames-00000{i}.tar" for i in range(3)]
    assert manifest["generator"]["seed"] == 7 and manifest["scene_ranges"] == [[0, 3]]
    import webdataset as wds

    samples = list(wds.WebDataset(str(tiny_dataset / "frames/frames-000001.tar"), shardshuffle=False))
    assert len(samples) == 24
    assert samples[0]["__key__"] == "s000001_v00_t0000" and samples[-1]["__key__"] == "s000001_v01_t0011"
    assert {"rgb.jpg", "depth.png", "inst.png", "json"} <= set(samples[0])


def test_output_bytes_do_not_depend_on_workers(tiny_dataset, tmp_path):
    result = run("collect", "--out", tmp_path / "w2", *ARGS, "--workers", 2, "--no-progress")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "w2") == tree_bytes(tiny_dataset)


def test_verify_passes_on_a_good_dataset(tiny_dataset):
    result = run("verify", tiny_dataset, "--decode", "--workers", 2)
    assert result.exit_code == 0, result.output
    assert "ok" in result.output and "72 samples" in result.output


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_verify_catches_a_flipped_byte(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path / "d")
    shard = root / "frames/frames-000002.tar"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    result = run("verify", root)
    assert result.exit_code == 1
    assert "frames-000002.tar: sha256 differs" in result.output


@pytest.mark.parametrize("damage,expected", [
    (lambda r: (r / "frames/frames-000001.tar").unlink(), "frames-000001.tar: missing"),
    (lambda r: (r / "frames/frames-000001.tar").write_bytes((r / "frames/frames-000001.tar").read_bytes()[:5000]), "truncated"),
    (lambda r: shutil.copy(r / "frames/frames-000001.tar", r / "frames/frames-000009.tar"), "does not list"),
    (lambda r: (r / "frames.parquet").write_bytes(b"junk"), "frames.parquet"),
])
def test_verify_names_the_file_and_the_problem(tiny_dataset, tmp_path, damage, expected):
    root = _copy(tiny_dataset, tmp_path / "d")
    damage(root)
    result = run("verify", root)
    assert result.exit_code == 1 and expected in result.output


def test_verify_reads_an_index_whose_row_groups_cut_across_shards(tiny_dataset, tmp_path):
    import pyarrow.parquet as pq

    from nrc_data.datasets.verify import verify
    from nrc_data.run.fileio import sha256_file, write_json_atomic

    def rewrite(root, table, **options):
        pq.write_table(table, root / "frames.parquet", **options)
        manifest = json.loads((root / "manifest.json").read_text())
        manifest["index"]["sha256"] = sha256_file(root / "frames.parquet")
        write_json_atomic(root / "manifest.json", manifest)

    root = _copy(tiny_dataset, tmp_path / "d")
    table = pq.read_table(root / "frames.parquet")
    rewrite(root, table, row_group_size=5)  # 24 rows a shard: groups straddle shards
    report = verify(root, workers=2)
    assert report.ok and report.samples == 72
    rewrite(root, table.take(list(range(0, 72, 2)) + list(range(1, 72, 2))))
    assert "frames.parquet: the rows of frames/frames-000000.tar are not together" in "\n".join(verify(root).problems)


def test_verify_refuses_what_is_not_a_dataset(tmp_path):
    result = run("verify", tmp_path)
    assert result.exit_code == 2 and "manifest.json: missing" in result.output
    (tmp_path / "manifest.json").write_text('{"kind": "frames"}')
    result = run("verify", tmp_path)
    assert result.exit_code == 2 and "not a valid manifest" in result.output
    assert run("verify", tmp_path / "nope").exit_code == 2


@pytest.mark.parametrize("args,message", [
    (["--actions", "0"], "--actions must be at least 1"),
    (["--scenes", "0"], "--scenes must be at least 1"),
    (["--videos-per-scene", "101"], "at most 100"),
    (["--fov", "200"], "field of view"),
    (["--resolution", "100000"], "at most 4096"),
    (["--scene-range", "2:9"], "--scene-range"),
    (["--scene-range", "a:b"], "--scene-range"),
    (["--workers", "0"], "--workers"),
    (["--scenes", str(10**20)], "--scenes must be at most 1000000"),  # hung building its scene list
    (["--seed", "-1"], "--seed must be at least 0"),
])
def test_bad_arguments_get_one_line_and_a_nonzero_exit(tmp_path, args, message):
    result = run("collect", "--out", tmp_path / "d", "--scenes", 3, "--actions", 5, *args)
    assert result.exit_code == 2
    assert message in result.output and len(result.output.strip().splitlines()) == 1


def test_an_out_holding_another_dataset_is_refused(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path / "d")
    result = run("collect", "--out", root, *ARGS[:-2], "--resolution", 64)
    assert result.exit_code == 2 and "other arguments" in result.output and "resolution" in result.output


def test_scene_ranges_collected_apart_merge_into_the_same_bytes(tiny_dataset, tmp_path):
    collect(tmp_path / "a", tiny_config(), range(0, 2))
    collect(tmp_path / "b", tiny_config(), range(2, 3))
    merge([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    assert tree_bytes(tmp_path / "m") == tree_bytes(tiny_dataset)
    # collect's own resume combines ranges in one directory too
    collect(tmp_path / "a", tiny_config(), range(2, 3))
    assert tree_bytes(tmp_path / "a") == tree_bytes(tiny_dataset)


def test_merge_refuses_datasets_of_other_collections(tmp_path):
    collect(tmp_path / "a", tiny_config(scenes=2, actions=3), range(0, 1))
    collect(tmp_path / "b", tiny_config(scenes=2, actions=4), range(1, 2))
    result = run("merge", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "m")
    assert result.exit_code == 2 and "other arguments" in result.output


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "Ctrl-C"])
def test_resume_after_a_kill_gives_the_uninterrupted_bytes(tmp_path, sig):
    scenes = 8  # enough that the signal lands mid-run even on a slow, busy machine
    collect(tmp_path / "ref", tiny_config(scenes=scenes))
    out = tmp_path / "d"
    args = [*ARGS[:1], str(scenes), *ARGS[2:]]
    cmd = [sys.executable, "-c", "from cli.data import main; main()", "collect", "--out", str(out), *args, "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    proc = subprocess.Popen(cmd, env=env)
    deadline = time.time() + 60
    while not list((out / "frames").glob("frames-*.tar")) and time.time() < deadline:
        time.sleep(0.005)
    proc.send_signal(sig)
    assert proc.wait() == (-signal.SIGKILL if sig == signal.SIGKILL else 130)
    assert not (out / "manifest.json").exists()
    done = list((out / "frames").glob("frames-*.tar"))
    assert 1 <= len(done) < scenes
    result = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert tree_bytes(out) == tree_bytes(tmp_path / "ref")


def test_a_half_written_scene_is_redone(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path / "d")
    # Killed between the part's rename and the tar's: a part without its tar, and a temp file.
    tar = root / "frames/frames-000001.tar"
    tar.rename(root / "frames/.frames-000001.tar.tmp")
    (root / "manifest.json").unlink()
    collect(root, tiny_config())
    assert tree_bytes(root) == tree_bytes(tiny_dataset)


def test_stats_prints_counts_and_classes(tiny_dataset):
    result = run("stats", tiny_dataset, "--sample", 8)
    assert result.exit_code == 0, result.output
    assert "scenes 3  videos 6  frames 72" in result.output
    assert "Wall" in result.output and "depth (m)" in result.output


def test_an_out_left_by_a_failed_run_can_be_reused(tmp_path, monkeypatch):
    import nrc_data.sources.collect as c

    def broken(cfg, index):
        raise MemoryError("simulated")
        yield

    monkeypatch.setattr(c, "render_scene", broken)
    with pytest.raises(MemoryError):
        collect(tmp_path / "d", tiny_config(scenes=1, actions=2))
    monkeypatch.undo()
    collect(tmp_path / "d", tiny_config(scenes=1, actions=3))  # other arguments, nothing finished: fine


def test_a_second_collect_on_the_same_out_is_refused_and_the_first_finishes_intact(tiny_dataset, tmp_path):
    out = tmp_path / "d"
    other = [*ARGS[:4], "--actions", 5, *ARGS[6:]]  # other arguments: it would claim the directory
    line = refused_while_another_runs(run, "nrc_data.sources.collect:render_scene", tmp_path / "gate",
                                      ["collect", "--out", out, *ARGS, "--no-progress"],
                                      ["collect", "--out", out, *other, "--no-progress"])
    assert str(out) in line and "in use by another run" in line and "nrc-data collect" in line
    assert run("verify", out).exit_code == 0
    assert tree_bytes(out) == tree_bytes(tiny_dataset)


@pytest.mark.parametrize("K", [[[40.0, 0.5, 24.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]],   # skew
                               [[40.0, 0.0, 24.0], [0.0, 40.0, 24.0], [0.0, 0.1, 1.0]]])  # last row
def test_verify_refuses_intrinsics_that_the_index_cannot_hold(tmp_path, K):
    from conftest import write_frames

    from nrc_data.geometry.camera import pose_from_heading

    root = write_frames(tmp_path / "d", [pose_from_heading([0, 1.5, 0], 0.0)] * 3, size=(48, 48), K=K)
    result = run("verify", root)
    assert result.exit_code == 1 and "s000000_v00_t0000: record's K" in result.output, result.output


def _edit_manifest(root, path, value):
    manifest = json.loads((root / "manifest.json").read_text())
    node = manifest
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("path,value", [
    (("counts", "scenes"), 9), (("counts", "videos"), 11), (("counts", "frames"), 70), (("scene_ranges",), [[0, 9]]),
    (("generator", "actions"), 300), (("generator", "resolution"), 256), (("generator", "videos_per_scene"), 3),
    (("generator", "scenes"), 2), (("generator", "fov"), 60.0),
])
def test_verify_checks_the_manifest_figures_against_the_data_and_stats_prints_the_data(tiny_dataset, tmp_path, path, value):
    root = _copy(tiny_dataset, tmp_path / "d")
    _edit_manifest(root, path, value)
    result = run("verify", root)
    assert result.exit_code == 1, result.output
    assert f"{root / 'manifest.json'}: {'.'.join(path)} is" in result.output
    result = run("stats", root, "--sample", 0)
    assert result.exit_code == 0, result.output
    assert "scenes 3  videos 6  frames 72" in result.output and "scene ranges [[0, 3]]" in result.output


def test_stats_names_classes_as_the_frames_do_not_as_an_edited_manifest_does(tiny_dataset, tmp_path):
    root = _copy(tiny_dataset, tmp_path / "d")
    manifest = json.loads((root / "manifest.json").read_text())
    _edit_manifest(root, ("classes",), {k: f"Renamed{k}" for k in manifest["classes"]})
    result = run("stats", root, "--sample", 8)
    assert result.exit_code == 0 and "Wall" in result.output and "Renamed" not in result.output, result.output


def test_stats_refuses_a_negative_sample(tiny_dataset):
    result = run("stats", tiny_dataset, "--sample", -1)  # it dropped the class statistics silently
    assert result.exit_code == 2 and "--sample must be at least 0" in result.output
    assert len(result.output.strip().splitlines()) == 1

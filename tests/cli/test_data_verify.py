"""nrc-data verify as a user runs it: a good dataset passes, damage is named by file and problem,
the manifest's figures are checked against the data; frame and pair datasets."""

import json
import shutil

import pytest
from click.testing import CliRunner
from conftest import edit_manifest

from cli.data import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_verify_passes_on_a_good_dataset(tiny_dataset):
    result = run("verify", tiny_dataset, "--decode", "--workers", 2)
    assert result.exit_code == 0, result.output
    assert "ok" in result.output and "72 samples" in result.output


def test_verify_catches_a_flipped_byte(tiny_dataset, tmp_path):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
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
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    damage(root)
    result = run("verify", root)
    assert result.exit_code == 1 and expected in result.output


def test_verify_refuses_what_is_not_a_dataset(tmp_path):
    result = run("verify", tmp_path)
    assert result.exit_code == 2 and "manifest.json: missing" in result.output
    (tmp_path / "manifest.json").write_text('{"kind": "frames"}')
    result = run("verify", tmp_path)
    assert result.exit_code == 2 and "not a valid manifest" in result.output
    assert run("verify", tmp_path / "nope").exit_code == 2


@pytest.mark.parametrize("K", [[[40.0, 0.5, 24.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]],   # skew
                               [[40.0, 0.0, 24.0], [0.0, 40.0, 24.0], [0.0, 0.1, 1.0]]])  # last row
def test_verify_refuses_intrinsics_that_the_index_cannot_hold(tmp_path, K):
    from conftest import write_frames

    from nrc_data.geometry.camera import pose_from_heading

    root = write_frames(tmp_path / "d", [pose_from_heading([0, 1.5, 0], 0.0)] * 3, size=(48, 48), K=K)
    result = run("verify", root)
    assert result.exit_code == 1 and "s000000_v00_t0000: record's K" in result.output, result.output


@pytest.mark.parametrize("path,value", [
    (("counts", "scenes"), 9), (("counts", "videos"), 11), (("counts", "frames"), 70), (("scene_ranges",), [[0, 9]]),
    (("generator", "actions"), 300), (("generator", "resolution"), 256), (("generator", "videos_per_scene"), 3),
    (("generator", "scenes"), 2), (("generator", "fov"), 60.0),
])
def test_verify_checks_the_manifest_figures_against_the_data_and_stats_prints_the_data(tiny_dataset, tmp_path, path, value):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    edit_manifest(root, path, value)
    result = run("verify", root)
    assert result.exit_code == 1, result.output
    assert f"{root / 'manifest.json'}: {'.'.join(path)} is" in result.output
    result = run("stats", root, "--sample", 0)
    assert result.exit_code == 0, result.output
    assert "scenes 3  videos 6  frames 72" in result.output and "scene ranges [[0, 3]]" in result.output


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


def test_a_version_1_dataset_verifies_reads_and_shards(tmp_path, monkeypatch):
    """Readers take the datasets written before schema version 2 (its records and manifest)."""
    import numpy as np
    from conftest import write_frames

    from nrc_data.contract import records, writer
    from nrc_data.contract.manifest import load_index
    from nrc_data.contract.reader import FrameReader
    from nrc_data.geometry.camera import pose_from_heading

    with monkeypatch.context() as m:  # the version-1 writer
        m.setattr(records, "SCHEMA_VERSION", 1)
        m.setattr(writer, "SCHEMA_VERSION", 1)
        root = write_frames(tmp_path / "v1", [pose_from_heading([0.1 * t, 1.5, 0.0], 5.0 * t) for t in range(6)])
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["schema_version"] == 1
    result = run("verify", root, "--decode")
    assert result.exit_code == 0, result.output
    with FrameReader(root) as reader:
        frame = reader.frame(load_index(root, manifest).to_pylist()[2])
    assert frame.record["schema_version"] == 1 and frame.record["t"] == 2
    np.testing.assert_allclose(frame.depth, 2.0)
    result = run("shard", root, "--out", tmp_path / "p", "--window", 3, "--split", "train=1", "--no-progress")
    assert result.exit_code == 0, result.output
    assert run("verify", tmp_path / "p").exit_code == 0
    assert json.loads((tmp_path / "p/manifest.json").read_text())["schema_version"] == 2


def test_verify_without_the_index_prints_one_problem_saying_it_is_missing(tiny_dataset, tmp_path):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    (root / "frames.parquet").unlink()
    result = run("verify", root)  # was: 67 problems, 20 "no row in the index" lines a shard
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [f"{root / 'frames.parquet'}: missing (listed in the manifest)",
                                                  f"nrc-data verify: 1 problem(s) in {root}"]


def test_verify_poses_names_a_wrong_frame_writes_the_report_and_draws_the_worst_pairs(tmp_path):
    import cv2
    import numpy as np
    from conftest import object_capture, write_scenes

    frames = object_capture(views=10)

    def transposed(record):
        pose = np.array(record["cam2world"])
        pose[:3, :3] = pose[:3, :3].T
        record["cam2world"] = pose.tolist()

    right = write_scenes(tmp_path / "right", {0: frames}, depth=False)
    result = run("verify", right, "--poses", "--no-progress")
    assert result.exit_code == 0, result.output
    assert "frames measured; epipolar error median" in result.output and "poses ok" in result.output
    wrong = write_scenes(tmp_path / "wrong", {0: frames}, {(0, 2): transposed}, depth=False)
    result = run("verify", wrong, "--poses", "--report", tmp_path / "r.json", "--preview", tmp_path / "worst.jpg",
                 "--no-progress")
    assert result.exit_code == 1, result.output
    assert f"{wrong}: frame s000000_v00_t0002: epipolar error" in result.output
    assert "nrc-data verify: 1 pose problem(s)" in result.output
    report = json.loads((tmp_path / "r.json").read_text())
    statuses = {f["key"]: f["status"] for f in report["frames"]}
    assert statuses.pop("s000000_v00_t0002") == "named" and set(statuses.values()) == {"ok"}
    assert cv2.imread(str(tmp_path / "worst.jpg")) is not None


def test_verify_poses_refuses_a_pair_dataset_and_its_options_without_it(tiny_pairs, tiny_dataset, tmp_path):
    result = run("verify", tiny_pairs, "--poses")
    assert result.exit_code == 2 and "--poses checks a frame dataset's cameras" in result.output, result.output
    result = run("verify", tiny_dataset, "--report", tmp_path / "r.json")
    assert result.exit_code == 2 and "--report needs --poses" in result.output
    result = run("verify", tiny_dataset, "--poses", "--preview", tmp_path / "worst.gif")
    assert result.exit_code == 2 and "--preview" in result.output and "must end in" in result.output


def test_verify_poses_of_frames_without_a_pair_says_they_are_unmeasured_and_draws_nothing(tmp_path):
    from conftest import write_frames

    from nrc_data.geometry.camera import pose_from_heading

    root = write_frames(tmp_path / "d", [pose_from_heading([0, 1.5, 0], 0.0)])  # one frame: nothing to pair
    result = run("verify", root, "--poses", "--preview", tmp_path / "worst.png", "--no-progress")
    assert result.exit_code == 0, result.output
    assert "scene 0: 0 of 1 frames measured; no frame named" in result.output
    assert f"no pair was measured: {tmp_path / 'worst.png'} not written" in result.output
    assert not (tmp_path / "worst.png").exists()

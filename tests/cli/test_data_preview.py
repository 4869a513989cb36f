"""nrc-data preview as a user runs it (with stats on the same pairs): a contact sheet in the
format its extension names and at most 2000 px wide, a broken record named by shard and pair,
the cameras picture of a pair or a frame dataset."""

import shutil

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import write_frames

from cli.data import main
from nrc_data.datasets import preview as preview_module
from nrc_data.geometry.camera import pose_from_heading


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_stats_and_preview(tiny_pairs, tmp_path):
    result = run("stats", tiny_pairs)
    assert result.exit_code == 0, result.output
    assert "train" in result.output and "angle_deg:" in result.output and "covisibility:" in result.output
    result = run("preview", tiny_pairs, "--out", tmp_path / "sheet.png", "--n", 4)
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape[1] >= 2 * 3 * 48 and sheet.shape[0] >= 2 * 48
    assert run("preview", tiny_pairs, "--out", tmp_path / "x.png", "--split", "nope").exit_code == 2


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


def test_a_sheet_of_large_frames_without_depth_is_at_most_2000_px_wide_and_says_it_draws_epipolar_lines(tmp_path):
    poses = [pose_from_heading([0.3 * i, 1.5, 0], 10.0 * i) for i in range(4)]
    data = write_frames(tmp_path / "d", poses, depth=False, size=(1600, 1200))
    assert run("shard", data, "--out", tmp_path / "p", "--window", 2, "--split", "train=1", "--no-progress").exit_code == 0
    result = run("preview", tmp_path / "p", "--out", tmp_path / "sheet.png", "--n", 3)
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert 1900 <= sheet.shape[1] <= 2000  # two columns of two 1600 px frames, scaled down
    heading = preview_module.text_band(preview_module.HEADING_EPIPOLAR, sheet.shape[1])
    assert "no depth" in preview_module.HEADING_EPIPOLAR
    np.testing.assert_array_equal(sheet[:len(heading), :, ::-1], heading)


def test_preview_cameras_draws_a_pair_or_a_frame_dataset_and_names_a_missing_scene(tiny_pairs, tiny_dataset, tmp_path):
    for data in (tiny_pairs, tiny_dataset):
        result = run("preview", data, "--cameras", "--scene", 2, "--out", tmp_path / "cams.png")
        assert result.exit_code == 0, result.output
        assert cv2.imread(str(tmp_path / "cams.png")).shape[1] == 1608  # the plan and the side view
    result = run("preview", tiny_pairs, "--cameras", "--scene", 9, "--out", tmp_path / "cams.png")
    assert result.exit_code == 2 and "no frames of scene 9" in result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("args,message", [
    (["--scene", 1], "--scene applies to --cameras only, not the contact sheet"),
    (["--cameras", "--n", 3], "--n applies to the contact sheet only, not --cameras"),
    (["--cameras", "--split", "test"], "--split applies to the contact sheet only, not --cameras"),
])
def test_an_option_the_picture_does_not_read_is_refused_in_one_line(tiny_pairs, tmp_path, args, message):
    result = run("preview", tiny_pairs, "--out", tmp_path / "x.png", *args)
    assert result.exit_code == 2 and result.output.strip().endswith(f"preview: error: {message}")
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.png").exists()

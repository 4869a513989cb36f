"""nrc-data export as a user runs it: one video, named or listed; an older export replaced whole,
a folder holding something else refused."""

import json

import pytest
from click.testing import CliRunner

from cli.data import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_export_needs_a_video_when_there_are_several(tiny_dataset, tmp_path):
    result = run("export", tiny_dataset, "--format", "transforms-json", "--out", tmp_path / "x")
    assert result.exit_code == 2 and "pick one with --scene and --video" in result.output


@pytest.mark.parametrize("args,message", [
    (["--scene", 9, "--video", 0], "no scene 9; it holds scenes [[0, 3]]"),
    (["--scene", 1, "--video", 7], "scene 1 has no video 7; its videos are [0, 1]"),
    (["--scene", 1], "scene 1 has videos [0, 1]: pick one with --video"),
    (["--video", 1], "pick a scene with --scene"),
])
def test_export_of_a_video_that_does_not_exist_lists_what_does(tiny_dataset, tmp_path, args, message):
    result = run("export", tiny_dataset, "--format", "transforms-json", "--out", tmp_path / "x", *args)
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and message in lines[0], result.output


def test_export_into_an_older_export_replaces_it_whole(tiny_dataset, exported, tmp_path):
    before = sorted(p.name for p in (exported / "images").iterdir())
    result = run("export", tiny_dataset, "--format", "transforms-json", "--out", exported, "--scene", 2, "--video", 1)
    assert result.exit_code == 0, result.output
    doc = json.loads((exported / "transforms.json").read_text())
    images = sorted(p.name for p in (exported / "images").iterdir())
    assert images == sorted(f["file_path"].split("/")[1] for f in doc["frames"]) and not set(images) & set(before)
    assert sorted(p.name for p in (exported / "depth").iterdir()) == sorted(f["depth_file_path"].split("/")[1] for f in doc["frames"])


def test_export_refuses_a_folder_that_holds_something_else(tiny_dataset, tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    result = run("export", tiny_dataset, "--format", "transforms-json", "--out", tmp_path / "mine", "--scene", 0, "--video", 0)
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and "not an export" in lines[0], result.output
    assert sorted(p.name for p in (tmp_path / "mine").iterdir() if p.name != ".nrc.lock") == ["notes.txt"]


def test_export_over_an_older_export_refuses_it_where_the_user_added_files_and_leaves_them(tiny_dataset, exported):
    (exported / "user.txt").write_text("keep me")
    (exported / "mydir").mkdir()
    result = run("export", tiny_dataset, "--format", "transforms-json", "--out", exported, "--scene", 2, "--video", 1)
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output  # was: exit 0, both gone
    assert f"{exported}: holds mydir/, which is no file of an export" in lines[0]
    assert (exported / "user.txt").read_text() == "keep me" and (exported / "mydir").is_dir()
    assert (exported / "transforms.json").is_file()  # the older export untouched

"""Scenes and videos under an import's root (sources/formats/discover.py): ROOT a capture,
ROOT/<scene>/ captures, ROOT/<scene>/<sequence>/ captures, in sorted name order."""

from pathlib import Path

import pytest

from nrc_data.sources.formats.discover import find_scenes
from nrc_data.sources.formats.transforms_json import videos_of as transforms_videos
from nrc_data.sources.imports import IngestError


def frames_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "frame-000000.color.png").touch()
    return path


def videos_of(path: Path):  # rgbd-folder's rule, without its module
    return [path] if path.is_dir() and (path / "frame-000000.color.png").exists() else None


def layout(scenes):
    return [(s.name, [v.name for v in s.videos], [v.path.name for v in s.videos]) for s in scenes]


def test_a_root_that_is_a_capture_is_one_scene_of_one_video(tmp_path):
    root = frames_folder(tmp_path / "fox")
    assert layout(find_scenes(root, videos_of, "frames")) == [("fox", ["fox"], ["fox"])]


def test_scene_folders_and_sequence_folders_in_sorted_name_order(tmp_path):
    for seq in ("seq-02", "seq-01", "seq-10"):
        frames_folder(tmp_path / "7scenes" / "chess" / seq)
    frames_folder(tmp_path / "7scenes" / "apartment")  # a scene of one video beside them
    (tmp_path / "7scenes" / "notes").mkdir()  # holds no capture: passed over
    frames_folder(tmp_path / "7scenes" / ".cache" / "x")
    (tmp_path / "7scenes" / "README.txt").touch()
    assert layout(find_scenes(tmp_path / "7scenes", videos_of, "frames")) == [
        ("apartment", ["apartment"], ["apartment"]),
        ("chess", ["chess/seq-01", "chess/seq-02", "chess/seq-10"], ["seq-01", "seq-02", "seq-10"])]


def test_transforms_json_files_are_the_videos_of_their_folder(tmp_path):
    lego = tmp_path / "synthetic" / "lego"
    lego.mkdir(parents=True)
    for name in ("transforms_test.json", "transforms_train.json", "transforms_val.json"):
        (lego / name).write_text("{}")
    assert layout(find_scenes(tmp_path / "synthetic", transforms_videos, "json")) == [
        ("lego", ["lego/transforms_train.json", "lego/transforms_val.json", "lego/transforms_test.json"],
         ["transforms_train.json", "transforms_val.json", "transforms_test.json"])]
    (lego / "transforms.json").write_text("{}")  # one file for every frame: it alone
    assert layout(find_scenes(lego / "transforms.json", transforms_videos, "json")) == [
        ("lego", ["lego/transforms.json"], ["transforms.json"])]


def test_a_tree_of_symlinks_is_read_as_the_paths_given(tmp_path):
    """cp -rs: real folders, every file a link into the original tree; a symlinked
    transforms_train.json ended in a raw "ValueError: ... is not in the subpath of ..." (exit 2)."""
    lego = tmp_path / "synthetic" / "lego"
    lego.mkdir(parents=True)
    for name in ("transforms_train.json", "transforms_val.json"):
        (lego / name).write_text("{}")
    linked = tmp_path / "linked" / "lego"
    linked.mkdir(parents=True)
    for name in ("transforms_train.json", "transforms_val.json"):
        (linked / name).symlink_to(lego / name)
    (tmp_path / "linked" / "chess").mkdir()
    (tmp_path / "linked" / "chess" / "seq-01").symlink_to(frames_folder(tmp_path / "7scenes" / "chess" / "seq-01"))
    assert layout(find_scenes(tmp_path / "linked", transforms_videos, "json")) == [
        ("lego", ["lego/transforms_train.json", "lego/transforms_val.json"],
         ["transforms_train.json", "transforms_val.json"])]
    assert layout(find_scenes(tmp_path / "linked", videos_of, "frames")) == [
        ("chess", ["chess/seq-01"], ["seq-01"])]  # a linked sequence folder keeps the name it has here


def test_a_root_without_captures_is_refused_saying_what_it_looked_for(tmp_path):
    (tmp_path / "empty" / "a" / "b" / "c").mkdir(parents=True)
    frames_folder(tmp_path / "empty" / "a" / "b" / "c" / "too-deep")
    with pytest.raises(IngestError, match=r"empty: holds no capture: expected frames in ROOT, ROOT/<scene>/ or "
                                          r"ROOT/<scene>/<sequence>/$"):
        find_scenes(tmp_path / "empty", videos_of, "frames")
    with pytest.raises(IngestError, match="nowhere: no such file or folder"):
        find_scenes(tmp_path / "nowhere", videos_of, "frames")
    for i in range(101):
        frames_folder(tmp_path / "many" / "scene" / f"seq-{i:03d}")
    with pytest.raises(IngestError, match="scene: 101 videos; a scene holds at most 100"):
        find_scenes(tmp_path / "many", videos_of, "frames")

"""The collection driver (sources/driver.py): the scenes an interrupted run finished are kept,
what it left half written is redone, and the same call resumes to the bytes of one run."""

import shutil

from conftest import tiny_config, tree_bytes

from nrc_data.sources.collect import collect


def test_a_half_written_scene_is_redone(tiny_dataset, tmp_path):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    # Killed between the part's rename and the tar's: a part without its tar, and a temp file.
    tar = root / "frames/frames-000001.tar"
    tar.rename(root / "frames/.frames-000001.tar.tmp")
    (root / "manifest.json").unlink()
    collect(root, tiny_config())
    assert tree_bytes(root) == tree_bytes(tiny_dataset)

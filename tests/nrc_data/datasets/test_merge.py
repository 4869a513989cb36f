"""Merging frame datasets (datasets/merge.py): scene ranges collected apart merge into the bytes
of one collection."""

from conftest import tiny_config, tree_bytes

from nrc_data.datasets.merge import merge
from nrc_data.sources.collect import collect


def test_scene_ranges_collected_apart_merge_into_the_same_bytes(tiny_dataset, tmp_path):
    collect(tmp_path / "a", tiny_config(), range(0, 2))
    collect(tmp_path / "b", tiny_config(), range(2, 3))
    merge([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    assert tree_bytes(tmp_path / "m") == tree_bytes(tiny_dataset)
    # collect's own resume combines ranges in one directory too
    collect(tmp_path / "a", tiny_config(), range(2, 3))
    assert tree_bytes(tmp_path / "a") == tree_bytes(tiny_dataset)

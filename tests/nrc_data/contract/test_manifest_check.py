"""A manifest's figures against its index (contract/manifest_check.py): gathered a row group at a
time as from the whole index, and each edited figure reported in one line naming manifest.json
and the field."""

import json
import re

import pyarrow.parquet as pq
import pytest

from nrc_data.contract.manifest_check import IndexFigures, manifest_problems


def manifest_and_figures(root, manifest=None):
    """The dataset's manifest (or ``manifest``, an edited one) and its index's figures, fed one
    row group at a time as verify does."""
    manifest = manifest or json.loads((root / "manifest.json").read_text())
    figures = IndexFigures(manifest)
    index = pq.ParquetFile(root / manifest["index"]["path"])
    for group in range(index.num_row_groups):
        figures.add(index.read_row_group(group))
    return manifest, figures


def test_the_figures_of_a_frame_index_are_its_rows_counted(tiny_dataset):
    manifest, figures = manifest_and_figures(tiny_dataset)
    rows = pq.read_table(tiny_dataset / "frames.parquet").to_pylist()
    assert pq.ParquetFile(tiny_dataset / "frames.parquet").num_row_groups == 3  # so it was fed in parts
    counts = {"scenes": len({r["scene"] for r in rows}), "videos": len({(r["scene"], r["video"]) for r in rows}),
              "frames": len(rows)}
    assert figures.figures() == {"counts": counts, "scene_ranges": [[0, 3]]}
    whole = IndexFigures(manifest).add(pq.read_table(tiny_dataset / "frames.parquet"))
    assert whole.figures() == figures.figures() and whole.videos == figures.videos
    assert manifest_problems(manifest, figures, "DATA/manifest.json") == []


@pytest.mark.parametrize("name,value,says", [
    ("videos", 11, "counts.videos is 11 but the index holds 6"),
    ("scenes", 2, "counts.scenes is 2 but the index holds 3"),
], ids=["videos", "scenes"])
def test_an_edited_frame_count_is_reported_naming_manifest_json_and_the_field(tiny_dataset, name, value, says):
    manifest, figures = manifest_and_figures(tiny_dataset)
    manifest["counts"][name] = value
    where = str(tiny_dataset / "manifest.json")
    assert manifest_problems(manifest, figures, where) == [f"{where}: {says}"]


def test_an_edited_pair_count_is_reported_naming_manifest_json_and_the_split(tiny_pairs):
    manifest, figures = manifest_and_figures(tiny_pairs)
    where = str(tiny_pairs / "manifest.json")
    assert manifest_problems(manifest, figures, where) == []
    train = pq.read_table(tiny_pairs / "pairs.parquet").column("split").to_pylist().count("train")
    assert train > 0 and figures.figures()["train"] == train
    manifest["counts"]["train"] = train + 1
    assert manifest_problems(manifest, figures, where) == [
        f"{where}: counts.train is {train + 1} but the index holds {train} train pairs"]


def test_an_edited_setting_is_reported_with_the_pair_that_contradicts_it(tiny_pairs):
    manifest, figures = manifest_and_figures(tiny_pairs)
    rows = pq.read_table(tiny_pairs / "pairs.parquet").to_pylist()
    widest = max(rows, key=lambda r: abs(r["src_t"] - r["tgt_t"]))
    gap = abs(widest["src_t"] - widest["tgt_t"])
    manifest["config"]["window"] = gap  # pairs must lie less than a window apart
    where = str(tiny_pairs / "manifest.json")
    assert manifest_problems(manifest, figures, where) == [  # the first of the widest pairs
        f"{where}: config.window is {gap} but pair {widest['key']} is {gap} frames apart"]


def test_an_imports_sources_must_match_the_scenes_and_videos_of_the_index(tiny_dataset):
    manifest, figures = manifest_and_figures(tiny_dataset)
    where = "DATA/manifest.json"
    manifest["sources"] = {str(s): {"name": f"room{s}", "videos": ["a", "b"]} for s in range(3)}
    assert manifest_problems(manifest, figures, where) == []
    manifest["sources"]["1"]["videos"] = ["a"]
    manifest["sources"]["2"]["name"] = "room0"
    manifest["sources"]["7"] = manifest["sources"].pop("0")
    assert manifest_problems(manifest, figures, where) == [
        f"{where}: sources lists scene 7, which the index does not hold",
        f"{where}: sources lacks scene 0 of the index",
        f"{where}: sources.1.videos names 1 videos but scene 1 holds 2",
        f"{where}: sources name 'room0' for 2 scenes (a split is keyed by it)"]


def test_a_nearest_pairing_is_checked_by_its_own_settings(tiny_dataset, tmp_path):
    from nrc_data.datasets.shard import ShardConfig, shard

    shard(tiny_dataset, tmp_path / "p", ShardConfig(pairing="nearest", min_baseline=0.01, frame_step=2, seed=3))
    manifest, figures = manifest_and_figures(tmp_path / "p")
    where = str(tmp_path / "p/manifest.json")
    rows = pq.read_table(tmp_path / "p/pairs.parquet").to_pylist()
    assert max(abs(r["src_t"] - r["tgt_t"]) for r in rows) > 8  # no window to lie within
    assert manifest_problems(manifest, figures, where) == []
    closest = min(rows, key=lambda r: r["baseline_m"])
    manifest["config"]["min_baseline"] = closest["baseline_m"] + 0.001
    manifest["counts"]["nearest"] -= 1
    assert manifest_problems(manifest, figures, where) == [
        f"{where}: counts.nearest is {len(rows) - 1} but the index holds {len(rows)} pairs (what the last filter kept)",
        f"{where}: config.min_baseline is {closest['baseline_m'] + 0.001} but pair {closest['key']} has "
        f"baseline_m {closest['baseline_m']}"]


def test_a_frame_step_widens_the_window_pairs_may_span(tiny_dataset, tmp_path):
    from nrc_data.datasets.shard import ShardConfig, shard

    shard(tiny_dataset, tmp_path / "p", ShardConfig(window=3, pairs_per_window=3, frame_step=2, seed=1))
    manifest, figures = manifest_and_figures(tmp_path / "p")
    where = str(tmp_path / "p/manifest.json")
    assert manifest_problems(manifest, figures, where) == []  # pairs 4 frames apart: 2 steps of 2
    manifest["config"]["frame_step"] = 1
    widest = max(pq.read_table(tmp_path / "p/pairs.parquet").to_pylist(), key=lambda r: abs(r["src_t"] - r["tgt_t"]))
    assert manifest_problems(manifest, figures, where) == [
        f"{where}: config.window is 3 but pair {widest['key']} is 4 frames apart"]


def test_the_frame_step_and_the_pairs_per_frame_are_checked_against_the_pairs(tiny_dataset, tmp_path):
    from nrc_data.datasets.shard import ShardConfig, shard

    shard(tiny_dataset, tmp_path / "p", ShardConfig(pairing="nearest", pairs_per_frame=2, frame_step=2, seed=3))
    manifest, figures = manifest_and_figures(tmp_path / "p")
    where = str(tmp_path / "p/manifest.json")
    assert manifest_problems(manifest, figures, where) == []
    manifest["config"].update(frame_step=4, pairs_per_frame=1)
    manifest, figures = manifest_and_figures(tmp_path / "p", manifest)
    rows = pq.read_table(tmp_path / "p/pairs.parquet").to_pylist()
    off = next(r for r in rows if r["src_t"] % 4 or r["tgt_t"] % 4)  # frames 2 apart: t = 2, 6, ... are not kept at 4
    step_problem, target_problem = manifest_problems(manifest, figures, where)
    assert step_problem == (f"{where}: config.frame_step is 4 but pair {off['key']} joins frames "
                            f"t = {off['src_t']} and {off['tgt_t']}")
    target = re.fullmatch(f"{re.escape(where)}: config.pairs_per_frame is 1 but target (\\S+) has 2 pairs",
                          target_problem).group(1)
    assert [r["tgt_key"] for r in rows].count(target) == 2

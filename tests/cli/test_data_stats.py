"""nrc-data stats as a user runs it."""

import json
import shutil

from click.testing import CliRunner
from conftest import edit_manifest

from cli.data import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_stats_prints_counts_and_classes(tiny_dataset):
    result = run("stats", tiny_dataset, "--sample", 8)
    assert result.exit_code == 0, result.output
    assert "scenes 3  videos 6  frames 72" in result.output
    assert "Wall" in result.output and "depth (m)" in result.output


def test_stats_names_classes_as_the_frames_do_not_as_an_edited_manifest_does(tiny_dataset, tmp_path):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    manifest = json.loads((root / "manifest.json").read_text())
    edit_manifest(root, ("classes",), {k: f"Renamed{k}" for k in manifest["classes"]})
    result = run("stats", root, "--sample", 8)
    assert result.exit_code == 0 and "Wall" in result.output and "Renamed" not in result.output, result.output


def test_stats_refuses_a_negative_sample(tiny_dataset):
    result = run("stats", tiny_dataset, "--sample", -1)  # it dropped the class statistics silently
    assert result.exit_code == 2 and "--sample must be at least 0" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_stats_and_bench_loader_refuse_what_is_not_a_dataset(tiny_dataset, tmp_path):
    result = run("stats", tmp_path / "nope")
    assert result.exit_code == 2 and "no such dataset" in result.output
    result = run("bench-loader", tiny_dataset, "--batches", 1, "--no-progress")
    assert result.exit_code == 2 and "expected a pairs dataset" in result.output

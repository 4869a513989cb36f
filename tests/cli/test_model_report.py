"""nrc-model report: segment's table with depth order, from the files the two commands wrote; a
broken or older file named in one line."""

import json

from click.testing import CliRunner

from cli.model import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_report_joins_segment_and_depth_order(tiny_checkpoint, tiny_dataset, tmp_path):
    seg = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 4,
              "--out", tmp_path / "seg", "--no-progress")
    do = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 4,
             "--protocol", "all", "--out", tmp_path / "do.json", "--no-progress")
    assert seg.exit_code == 0 and do.exit_code == 0
    described = json.loads((tmp_path / "seg/classes.json").read_text())["classes"]
    assert "Wall" in {c["class_name"] for c in described}  # not scored by the paper protocol, yet a code holds it
    result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 0 and "depth order" in result.output and "kmeans_rgb" in result.output
    assert "FG class" in result.output and "NMI fg" in result.output and "kmeans_global_rgb" in result.output
    metrics = json.loads((tmp_path / "seg/metrics.json").read_text())
    del metrics["ari_class"]  # as an older segment wrote it
    (tmp_path / "seg/metrics.json").write_text(json.dumps(metrics))
    result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 2 and "older nrc-model segment" in result.output


def test_report_names_a_broken_input_file(tiny_checkpoint, tiny_dataset, tmp_path):
    seg = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
              "--out", tmp_path / "seg", "--no-progress")
    assert seg.exit_code == 0, seg.output
    depth = {"{": "not a readable JSON file", "[1]": "not a JSON object",
             '{"n_pairs": 3}': "no accuracy, baseline (written by an older nrc-model depth-order"}
    for text, says in depth.items():  # a KeyError traceback, or a JSON error naming no file
        (tmp_path / "do.json").write_text(text)
        result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
        assert result.exit_code == 2 and f"{tmp_path / 'do.json'}: " in result.output and says in result.output, \
            (text, result.output)
        assert len(result.output.strip().splitlines()) == 1
    result = run("report", "--segment", tmp_path / "nope", "--depth-order", tmp_path / "nope.json")
    assert result.exit_code == 2 and "nope" in result.output and len(result.output.strip().splitlines()) == 1

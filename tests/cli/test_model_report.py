"""nrc-model report: segment's table with depth order, from the files the two commands wrote; a
broken, older or malformed file named in one line; results of another checkpoint refused."""

import json

import pytest
import torch
from click.testing import CliRunner

from cli.model import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_report_joins_segment_and_depth_order(tiny_checkpoint, tiny_dataset, tmp_path):
    seg = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 4,
              "--out", tmp_path / "seg", "--no-progress")
    do = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 4,
             "--out", tmp_path / "do.json", "--no-progress")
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
             '{"n_pairs": 3}': "no accuracy, baseline, frames (written by an older nrc-model depth-order",
             "[" * 100_000 + "]" * 100_000: "not a readable JSON file (nested too deeply)",  # a RecursionError
             '{"n_pairs": ' + "3" * 5000 + "}": "not a readable JSON file (Exceeds the limit"}  # without the file
    for text, says in depth.items():  # a KeyError traceback, or a JSON error naming no file
        (tmp_path / "do.json").write_text(text)
        result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
        assert result.exit_code == 2 and f"{tmp_path / 'do.json'}: " in result.output and says in result.output, \
            (text, result.output)
        assert len(result.output.strip().splitlines()) == 1
    result = run("report", "--segment", tmp_path / "nope", "--depth-order", tmp_path / "nope.json")
    assert result.exit_code == 2 and "nope" in result.output and len(result.output.strip().splitlines()) == 1


GOOD_DEPTH = {"accuracy": 0.5, "n_pairs": 3, "frames": 2, "baseline": {"name": "k", "accuracy": 0.5, "n_pairs": 3}}


@pytest.mark.parametrize("edit, says", [
    ({"baseline": 5}, "baseline must be an object, got 5"),  # was a TypeError traceback
    ({"baseline": {}}, "no baseline.name, baseline.accuracy, baseline.n_pairs"),  # a KeyError
    ({"accuracy": float("nan")}, "accuracy must be a number in [0, 1] or null (unscored), got nan"),  # printed nan
    ({"accuracy": 1.5}, "accuracy must be a number in [0, 1]"),
    ({"n_pairs": -1}, "n_pairs must be an integer >= 0, got -1"),
    ({"baseline": {"name": 3, "accuracy": 0.5, "n_pairs": 3}}, "baseline.name must be a string, got 3"),
    ({"ties": "x"}, "ties must be an integer >= 0, got 'x'"),  # these were accepted
    ({"ties": 4}, "ties must be at most n_pairs (3), got 4"),
    ({"baseline": {"name": "k", "accuracy": 0.5, "n_pairs": 3, "ties": 9}}, "baseline.ties must be at most baseline"),
    ({"scored_frames": 3}, "scored_frames must be at most frames (2), got 3"),
])
def test_a_depth_order_file_of_the_wrong_structure_is_one_line_naming_it(segmented, tmp_path, edit, says):
    (tmp_path / "do.json").write_text(json.dumps({**GOOD_DEPTH, **edit}))
    result = run("report", "--segment", segmented, "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 2 and f"{tmp_path / 'do.json'}: {says}" in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("edit, says", [
    (lambda m: m["baselines"]["kmeans_rgb"].pop("shared_labels"), "no baselines.kmeans_rgb.shared_labels"),  # KeyError
    (lambda m: m.update(baselines=list(m["baselines"])), "baselines must be an object, got ["),  # AttributeError
    (lambda m: m.update(ari="0.5"), "ari must be a number in [-1, 1] or null (unscored), got '0.5'"),
    (lambda m: m.update(ari=7.0), "ari must be a number in [-1, 1] or null (unscored), got 7.0"),  # was printed
    (lambda m: m.update(category_nmi=-5.0), "category_nmi must be a number in [0, 1] or null (unscored), got -5.0"),
    (lambda m: m["baselines"]["random"].update(code_purity_fg=1.5), "baselines.random.code_purity_fg must be a number"),
    (lambda m: m.update(scored_frames=99), "scored_frames must be at most frames (2), got 99"),
    (lambda m: m.update(frames=2.5), "frames must be an integer >= 0, got 2.5"),
    (lambda m: m["baselines"].update(random=7), "baselines.random must be an object, got 7"),
])
def test_a_segment_metrics_file_of_the_wrong_structure_is_one_line_naming_it(segmented, tmp_path, edit, says):
    metrics = json.loads((segmented / "metrics.json").read_text())
    edit(metrics)
    (segmented / "metrics.json").write_text(json.dumps(metrics))
    (tmp_path / "do.json").write_text(json.dumps(GOOD_DEPTH))
    result = run("report", "--segment", segmented, "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 2 and f"{segmented / 'metrics.json'}: {says}" in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.fixture
def segmented(tiny_checkpoint, tiny_dataset, tmp_path):
    """A segment output of 2 frames of the tiny checkpoint (a copy of its own for each test)."""
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
                 "--out", tmp_path / "seg", "--no-progress")
    assert result.exit_code == 0, result.output
    return tmp_path / "seg"


def test_results_of_another_checkpoint_are_refused_and_files_without_identity_warned_of(tiny_checkpoint, tiny_dataset,
                                                                                        segmented, tmp_path):
    state = torch.load(tiny_checkpoint, weights_only=False)
    state["step"] += 1  # the same weights, another file: another identity
    torch.save(state, tmp_path / "other.pt")
    for checkpoint, name in ((tmp_path / "other.pt", "other.json"), (tiny_checkpoint, "same.json")):
        result = run("depth-order", "--checkpoint", checkpoint, "--frames", tiny_dataset, "--max-frames", 1,
                     "--out", tmp_path / name, "--no-progress")
        assert result.exit_code == 0, result.output
    result = run("report", "--segment", segmented, "--depth-order", tmp_path / "other.json")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert f"{tmp_path / 'other.json'}: made with another checkpoint than {segmented / 'metrics.json'}" in result.output
    assert run("report", "--segment", segmented, "--depth-order", tmp_path / "same.json").exit_code == 0
    older = json.loads((tmp_path / "same.json").read_text())
    del older["identity"]
    (tmp_path / "same.json").write_text(json.dumps(older))
    result = run("report", "--segment", segmented, "--depth-order", tmp_path / "same.json")
    assert result.exit_code == 0 and "depth order" in result.stdout
    assert result.stderr.startswith(f"nrc-model report: warning: {tmp_path / 'same.json'}: records no checkpoint")


def test_results_of_another_split_or_protocol_are_refused_naming_both(tiny_checkpoint, tiny_dataset, tiny_pairs,
                                                                      segmented, tmp_path):
    # segmented: every scene, protocol paper; these depth orders were joined with it without a word
    identity = json.loads((segmented / "metrics.json").read_text())["identity"]
    assert (identity["split"], identity["split_from_sha256"], identity["max_frames"]) == (None, None, 2)
    cases = {"split.json": (["--split-from", tiny_pairs], "made with another split than {seg} ('test' of pairs sha256 "),
             "all.json": (["--protocol", "all"], "made with another protocol than {seg} (all against paper)")}
    for name, (extra, says) in cases.items():
        result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 1,
                     "--out", tmp_path / name, "--no-progress", *extra)
        assert result.exit_code == 0, result.output
        result = run("report", "--segment", segmented, "--depth-order", tmp_path / name)
        assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
        assert f"{tmp_path / name}: {says.format(seg=segmented / 'metrics.json')}" in result.output, result.output

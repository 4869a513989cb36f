"""nrc-model depth-order end to end on the tiny checkpoint; bad input in one line."""

import json

from click.testing import CliRunner
from conftest import write_frames

from cli.model import main
from nrc_data.geometry.camera import pose_from_heading


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_depth_order_reports_nrc_and_a_baseline(tiny_checkpoint, tiny_dataset, tmp_path):
    result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 6,
                 "--pairs", 50, "--protocol", "all", "--out", tmp_path / "do.json", "--no-progress")
    assert result.exit_code == 0, result.output
    out = json.loads((tmp_path / "do.json").read_text())
    assert 0 < out["n_pairs"] <= 50 and 0 <= out["accuracy"] <= 1
    assert out["baseline"]["n_pairs"] > 0
    assert result.output.splitlines()[0] == f"{out['n_pairs']} object pairs for depth order, from 6 frames, protocol all"
    assert result.output.splitlines()[1].split() == ["method", "accuracy", "pairs"]
    assert out["scored_frames"] == out["frames"] == 6 and out["protocol"] == "all"
    assert set(out["identity"]) == {"checkpoint_sha256", "frames_sha256", "split", "split_from_sha256", "max_frames"}
    assert (out["identity"]["split"], out["identity"]["split_from_sha256"], out["identity"]["max_frames"]) == \
        (None, None, 6)  # every scene: no split


def test_frames_without_depth_are_not_scored_and_it_says_so(tiny_checkpoint, tmp_path):
    no_depth = write_frames(tmp_path / "nodepth", [pose_from_heading([0, 1.5, 0], 0.0)] * 3, depth=False)
    result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", no_depth, "--out", tmp_path / "d.json",
                 "--no-progress")  # was: refused, "this command needs depth maps"
    assert result.exit_code == 0, result.output
    assert result.output.strip() == "depth order, protocol paper: nothing scored (none of the 3 frames has both depth and an instance map)"
    out = json.loads((tmp_path / "d.json").read_text())
    assert (out["accuracy"], out["n_pairs"], out["scored_frames"], out["frames"]) == (None, 0, 0, 3)


def test_bad_inputs_get_one_line_errors(tiny_checkpoint, tiny_dataset, tmp_path):
    cases = [
        (["--frames", tiny_dataset, "--stride", 100000, "--no-progress"], "--stride 100000 is larger than frame"),
        (["--frames", tiny_dataset, "--stride", 0], "--stride must be at least 1, got 0"),
        (["--frames", tiny_dataset, "--pairs", 0], "--pairs must be at least 1, got 0"),
    ]
    for args, message in cases:
        result = run("depth-order", "--checkpoint", tiny_checkpoint, "--out", tmp_path / "d.json", *args)
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1

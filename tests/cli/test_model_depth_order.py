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
    assert result.output.splitlines()[0].split() == ["method", "accuracy", "pairs"]


def test_bad_inputs_get_one_line_errors(tiny_checkpoint, tiny_dataset, tmp_path):
    no_depth = write_frames(tmp_path / "nodepth", [pose_from_heading([0, 1.5, 0], 0.0)] * 3, depth=False)
    cases = [
        (["--frames", no_depth], "needs depth maps"),
        (["--frames", tiny_dataset, "--stride", 100000, "--no-progress"], "--stride 100000 is larger than frame"),
        (["--frames", tiny_dataset, "--stride", 0], "--stride must be at least 1, got 0"),
        (["--frames", tiny_dataset, "--pairs", 0], "--pairs must be at least 1, got 0"),
    ]
    for args, message in cases:
        result = run("depth-order", "--checkpoint", tiny_checkpoint, "--out", tmp_path / "d.json", *args)
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1

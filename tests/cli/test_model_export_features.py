"""nrc-model export-features end to end on the tiny checkpoint; bad input in one line."""

import json

import pyarrow.parquet as pq
from click.testing import CliRunner

from cli.model import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_export_features_writes_codes_and_pooled_instance_codes(tiny_checkpoint, tiny_dataset, tmp_path):
    result = run("export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 5,
                 "--grid", 4, "--out", tmp_path / "feats", "--no-progress")
    assert result.exit_code == 0, result.output
    table = pq.read_table(tmp_path / "feats/features.parquet")
    meta = json.loads((tmp_path / "feats/meta.json").read_text())
    assert table.num_rows == 5 and meta["shapes"] == {"codes": [24, 24], "instance": [4, 4, 64]}
    assert len(table.column("codes")[0]) == 24 * 24 and len(table.column("instance")[0]) == 4 * 4 * 64


def test_export_features_refuses_bad_input(tiny_checkpoint, tiny_dataset, tmp_path):
    cases = [
        (["--grid", 0], "--grid must be at least 1"),
        (["--max-frames", 0], "--max-frames must be at least 1"),
        (["--grid", 100000], "--grid 100000 is larger than the feature map (24 x 24 cells"),
    ]
    for args, message in cases:
        result = run("export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, *args,
                     "--out", tmp_path / "f", "--no-progress")
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1

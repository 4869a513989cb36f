"""Every nrc-data command that writes a directory refuses one another run holds, in one line,
before writing anything."""

import pytest
from click.testing import CliRunner
from conftest import lock_holder

from cli.data import main
from nrc_data.run.lock import LOCK_NAME


def _commands(data, out, tmp_path):
    if not (tmp_path / "tj").exists():
        assert CliRunner().invoke(main, ["export", str(data), "--format", "transforms-json", "--scene", "0",
                                         "--video", "0", "--out", str(tmp_path / "tj")]).exit_code == 0
    return {
        "collect": ["collect", "--out", out, "--scenes", 1, "--actions", 2, "--resolution", 16],
        "merge": ["merge", data, "--out", out],
        "shard": ["shard", data, "--out", out, "--window", 5],
        "ingest": ["ingest", tmp_path / "tj", "--format", "transforms-json", "--out", out],
        "export": ["export", data, "--format", "transforms-json", "--scene", 0, "--video", 0, "--out", out],
    }


@pytest.mark.parametrize("command", ["collect", "merge", "shard", "ingest", "export"])
def test_every_command_that_writes_a_directory_refuses_a_held_one_before_writing(tiny_dataset, tmp_path, command):
    out = tmp_path / "out"
    args = _commands(tiny_dataset, out, tmp_path)[command]
    proc = lock_holder(out)
    try:
        result = CliRunner().invoke(main, [str(a) for a in args])
        lines = result.output.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1, result.output
        assert str(out) in lines[0] and "in use by another run" in lines[0]
        assert [p.name for p in out.iterdir()] == [LOCK_NAME]  # nothing claimed, cleaned or written
    finally:
        proc.kill()
        proc.wait()

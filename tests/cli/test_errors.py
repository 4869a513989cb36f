"""One-line errors: bad input is one line and exit status 2; NRC_TRACEBACK=1 shows the traceback."""

import pytest
from click.testing import CliRunner

from cli.data import main


def run(tmp_path, env=None):
    return CliRunner().invoke(main, ["collect", "--out", str(tmp_path / "d"), "--actions", "0"], env=env, prog_name="nrc-data")


def test_bad_input_is_one_line_without_a_traceback(tmp_path):
    result = run(tmp_path)
    assert result.exit_code == 2
    assert result.stderr.splitlines() == ["nrc-data collect: error: --actions must be at least 1, got 0"]


def test_nrc_traceback_shows_where_the_error_came_from_then_the_same_line(tmp_path):
    result = run(tmp_path, env={"NRC_TRACEBACK": "1"})
    assert result.exit_code == 2
    lines = result.stderr.splitlines()
    assert lines[0] == "Traceback (most recent call last):"
    assert any("__post_init__" in line for line in lines)  # the frame that raised it
    assert lines[-1] == "nrc-data collect: error: --actions must be at least 1, got 0"


def test_the_library_names_settings_and_the_cli_names_its_options(tmp_path):
    import pytest

    from nrc_data.datasets.shard import ShardConfig
    with pytest.raises(ValueError, match="^`window` must be at least 2, got 1$"):
        ShardConfig(window=1)
    result = CliRunner().invoke(main, ["shard", str(tmp_path), "--out", str(tmp_path / "p"), "--window", "1"],
                                prog_name="nrc-data")
    assert result.stderr.splitlines() == ["nrc-data shard: error: --window must be at least 2, got 1"]


def test_a_setting_named_by_its_long_option_maps_though_its_parameter_is_named_otherwise(tmp_path):
    # ingest's --format is the parameter fmt; the library says `format`
    result = CliRunner().invoke(main, ["ingest", str(tmp_path), "--format", "transforms-json", "--out",
                                       str(tmp_path / "o"), "--colmap-model", "2"], prog_name="nrc-data")
    assert result.exit_code == 2
    assert "--colmap-model applies to --format colmap only, not transforms-json" in result.stderr


def test_ctrl_c_before_a_command_begins_its_work_is_exit_130_and_one_line(tmp_path, monkeypatch):
    import cli.data

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt  # the user's Ctrl-C while the command still reads its settings

    monkeypatch.setattr(cli.data, "parse_scene_range", interrupted)
    result = CliRunner().invoke(main, ["collect", "--out", str(tmp_path / "d")], prog_name="nrc-data")
    assert result.exit_code == 130  # was click's "Aborted!" and exit 1
    assert result.stderr.splitlines() == ["nrc-data collect: interrupted; nothing is left half-written (every write is "
                                          "atomic): run the same command again"]


def test_a_reader_that_leaves_the_pipe_ends_the_command_quietly_as_sigpipe_would(tiny_dataset):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", "from cli.data import main; main(prog_name='nrc-data')", "stats",
                             str(tiny_dataset)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(root)})
    proc.stdout.close()  # as `| head -0` does, before the command prints
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141 and err == b""  # was "error: [Errno 32] Broken pipe" and exit 2


@pytest.mark.parametrize("args", [["collect", "--actions", "3"], ["shard", "{frames}"], ["merge", "{frames}"],
                                  ["export", "{frames}", "--format", "transforms-json", "--scene", "0", "--video", "0"],
                                  ["ingest", "{exported}", "--format", "transforms-json"]])
def test_an_out_folder_that_is_a_dangling_symlink_is_one_line_naming_it(tiny_dataset, exported, tmp_path, args):
    (tmp_path / "dl").symlink_to(tmp_path / "nowhere")
    args = [a.format(frames=tiny_dataset, exported=exported) for a in args]
    result = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "dl")], prog_name="nrc-data")
    assert result.exit_code == 2 and result.stderr == (  # was "[Errno 17] File exists: '.../dl'"
        f"nrc-data {args[0]}: error: {tmp_path / 'dl'}: a symlink to {tmp_path / 'nowhere'}, which does not exist; "
        "make that folder, or use another\n")

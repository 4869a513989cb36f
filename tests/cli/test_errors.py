"""One-line errors: bad input is one line and exit status 2; NRC_TRACEBACK=1 shows the traceback."""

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

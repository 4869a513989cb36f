"""nrc-data merge as a user runs it."""

from click.testing import CliRunner
from conftest import tiny_config

from cli.data import main
from nrc_data.sources.collect import collect


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_merge_refuses_datasets_of_other_collections(tmp_path):
    collect(tmp_path / "a", tiny_config(scenes=2, actions=3), range(0, 1))
    collect(tmp_path / "b", tiny_config(scenes=2, actions=4), range(1, 2))
    result = run("merge", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "m")
    assert result.exit_code == 2 and "other arguments" in result.output

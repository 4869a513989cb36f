"""nrc-data merge as a user runs it."""

import pytest
from click.testing import CliRunner
from conftest import PATHOLOGICAL_JSON, tiny_config

from cli.data import main
from nrc_data.sources.collect import collect


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_merge_refuses_datasets_of_other_collections(tmp_path):
    collect(tmp_path / "a", tiny_config(scenes=2, actions=3), range(0, 1))
    collect(tmp_path / "b", tiny_config(scenes=2, actions=4), range(1, 2))
    result = run("merge", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "m")
    assert result.exit_code == 2 and "other arguments" in result.output


def test_merge_refuses_imports_saying_to_import_the_scenes_together(tmp_path):
    from conftest import write_named_scenes

    write_named_scenes(tmp_path / "a", ["kitchen"])
    (tmp_path / "a/parts/generator.json").write_text('{"backend": "rgbd-folder", "seed": 0}')
    result = run("merge", tmp_path / "a", "--out", tmp_path / "m")
    assert result.exit_code == 2 and "made by nrc-data ingest (rgbd-folder)" in result.output
    assert "import the scenes together" in result.output and not (tmp_path / "m").exists()


@pytest.mark.parametrize("name", ["deep", "bigint"])
def test_a_generator_json_nested_too_deeply_or_with_a_5000_digit_number_is_one_line_naming_it(tmp_path, name):
    collect(tmp_path / "a", tiny_config(scenes=1, actions=3))
    text, reason = PATHOLOGICAL_JSON[name]
    (tmp_path / "a/parts/generator.json").write_text(text)
    result = run("merge", tmp_path / "a", "--out", tmp_path / "m")
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output  # was a RecursionError traceback
    assert f"{tmp_path / 'a/parts/generator.json'}: not a readable JSON file" in lines[0] and reason in lines[0]

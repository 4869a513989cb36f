"""nrc_data/run/fileio.py's JSON reader: whatever a file holds, a failure is one ValueError
naming the file, never a RecursionError or a message without it."""

import pytest
from conftest import PATHOLOGICAL_JSON as PATHOLOGICAL

from nrc_data.run.fileio import read_json, read_json_object


@pytest.mark.parametrize("name", sorted(PATHOLOGICAL))
def test_a_file_that_does_not_parse_is_a_value_error_naming_it(tmp_path, name):
    text, reason = PATHOLOGICAL[name]
    path = tmp_path / "x.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    for read in (read_json, lambda p: read_json_object(p, (), "nrc-model segment")):
        with pytest.raises(ValueError, match=f"^{path}: not a readable JSON file \\(") as e:
            read(path)
        assert reason in str(e.value) and "\n" not in str(e.value)


def test_read_json_reads_any_json_value(tmp_path):
    (tmp_path / "x.json").write_text('[1, {"a": null}]')
    assert read_json(tmp_path / "x.json") == [1, {"a": None}]


# The JSON the tool reads elsewhere than through fileio's reader: its own package's schemas,
# and the loader's per-sample records (its hot path, which parses with orjson and names the
# shard and key itself).
OTHER_JSON_READERS = {"nrc_data/run/fileio.py", "nrc_data/contract/schemas.py", "nrc_data/loading/decode.py"}


def test_every_json_the_tool_reads_goes_through_the_one_reader():
    from conftest import ROOT

    readers = [f"{path.relative_to(ROOT)}:{n}" for package in ("nrc_data", "nrc_model", "cli")
               for path in sorted((ROOT / package).rglob("*.py"))
               if str(path.relative_to(ROOT)) not in OTHER_JSON_READERS
               for n, line in enumerate(path.read_text().splitlines(), 1)
               if "json.load(" in line or "json.loads(" in line and "json.loads(json.dumps(" not in line]
    assert readers == []  # was: transforms.json, classes.json, parts/generator.json, records, parquet metadata

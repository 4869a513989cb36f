"""nrc_data/run/fileio.py's JSON reader: whatever a file holds, a failure is one ValueError
naming the file, never a RecursionError or a message without it."""

import pytest

from nrc_data.run.fileio import read_json, read_json_object

PATHOLOGICAL = {
    "deep": ("[" * 100_000 + "]" * 100_000, "nested too deeply"),  # was a RecursionError traceback
    "bigint": ('{"a": ' + "9" * 5000 + "}", "Exceeds the limit"),  # was a ValueError naming no file
    "utf8": (b"{\"a\": \"\xff\"}", "codec can't decode"),
    "syntax": ("{", "Expecting property name"),
}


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

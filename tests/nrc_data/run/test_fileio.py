"""nrc_data/run/fileio.py: its JSON reader (whatever a file holds, a failure is one ValueError
naming the file, never a RecursionError or a message without it) and its atomic writes (a
full disk names the file being written), the folders it makes (a file or a dangling symlink
in the way is named)."""

import errno
import os

import pytest
from conftest import PATHOLOGICAL_JSON as PATHOLOGICAL

from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import (
    atomic_path,
    check_file_target,
    fsync_path,
    make_folder,
    read_json,
    read_json_object,
    write_json_atomic,
)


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


# --- a full disk names the file being written ---------------------------------------------------

def no_space(*args):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write() and fsync() raise it: naming no file


def test_a_write_failing_for_want_of_space_names_the_file_and_leaves_nothing(tmp_path):
    path = tmp_path / "d" / "shard.tar"
    with pytest.raises(OSError) as e:
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"half")
            no_space()
    assert str(e.value) == f"[Errno 28] No space left on device: '{path}'"  # was: naming no file
    assert e.value.errno == errno.ENOSPC and os.listdir(tmp_path / "d") == []


def test_an_fsync_failing_names_the_file_not_its_temporary(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(OSError, match=f"^\\[Errno 28\\] No space left on device: '{tmp_path / 'a.json'}'$"):
        write_json_atomic(tmp_path / "a.json", {"a": 1})


def test_a_flush_of_one_file_inside_anothers_block_names_its_own(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(OSError) as e:
        with atomic_path(tmp_path / "shard.tar") as tar_tmp:
            tar_tmp.write_bytes(b"tar")
            with atomic_path(tmp_path / "part.parquet") as part_tmp:  # as the shard store writes a shard's part
                part_tmp.write_bytes(b"part")
                fsync_path(tar_tmp)  # the tar's flush, finished inside the part's block
    assert e.value.filename == str(tmp_path / "shard.tar")


def test_an_error_naming_another_file_keeps_its_name(tmp_path):
    with pytest.raises(FileNotFoundError) as e:
        with atomic_path(tmp_path / "copy") as tmp:
            (tmp_path / "missing").read_bytes()  # a source read while writing
    assert e.value.filename == str(tmp_path / "missing")


def test_a_dangling_symlink_where_a_folder_goes_is_named_as_one(tmp_path):
    (tmp_path / "dl").symlink_to("nowhere")
    says = f"^{tmp_path / 'dl'}: a symlink to nowhere, which does not exist"
    for folder in (tmp_path / "dl", tmp_path / "dl" / "sub"):
        with pytest.raises(DatasetError, match=says):  # was "[Errno 17] File exists: '.../dl'"
            make_folder(folder)
    with pytest.raises(DatasetError, match=says):
        check_file_target(tmp_path / "dl" / "result.json")

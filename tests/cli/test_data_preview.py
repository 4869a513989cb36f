"""nrc-data preview as a user runs it (with stats on the same pairs): a contact sheet in the
format its extension names, a broken record named by shard and pair."""

import shutil

import cv2
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cli.data import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_stats_and_preview(tiny_pairs, tmp_path):
    result = run("stats", tiny_pairs)
    assert result.exit_code == 0, result.output
    assert "train" in result.output and "angle_deg:" in result.output and "covisibility:" in result.output
    result = run("preview", tiny_pairs, "--out", tmp_path / "sheet.png", "--n", 4)
    assert result.exit_code == 0, result.output
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape[1] >= 2 * 3 * 48 and sheet.shape[0] >= 2 * 48
    assert run("preview", tiny_pairs, "--out", tmp_path / "x.png", "--split", "nope").exit_code == 2


def test_preview_names_the_shard_and_pair_of_a_broken_record(tiny_pairs, tmp_path):
    out = shutil.copytree(tiny_pairs, tmp_path / "p")
    row = pq.read_table(out / "pairs.parquet").to_pylist()[0]
    tar = out / row["shard"]
    data = bytearray(tar.read_bytes())
    data[row["json_offset"]:row["json_offset"] + row["json_size"]] = b"{" * row["json_size"]
    tar.write_bytes(bytes(data))
    result = run("preview", out, "--out", tmp_path / "sheet.png", "--split", row["split"])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert f"{tar}: pair {row['key']}" in lines[0]


@pytest.mark.parametrize("name,magic", [("sheet.jpg", b"\xff\xd8"), ("sheet.jpeg", b"\xff\xd8"), ("sheet.png", b"\x89PNG")])
def test_preview_encodes_by_the_extension(tiny_pairs, tmp_path, name, magic):
    result = run("preview", tiny_pairs, "--out", tmp_path / name, "--n", 2)
    assert result.exit_code == 0, result.output
    assert (tmp_path / name).read_bytes().startswith(magic)  # a .jpg held PNG bytes


@pytest.mark.parametrize("name", ["sheet.gif", "sheet"])
def test_preview_refuses_an_extension_it_cannot_write(tiny_pairs, tmp_path, name):
    result = run("preview", tiny_pairs, "--out", tmp_path / name, "--n", 2)
    assert result.exit_code == 2 and "--out" in result.output and ".png" in result.output
    assert not (tmp_path / name).exists()

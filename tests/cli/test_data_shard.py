"""nrc-data shard as a user runs it."""

import shutil

import pyarrow.parquet as pq
from click.testing import CliRunner
from conftest import SHARD_ARGS, resign_shard

from cli.data import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_a_task_error_is_the_same_one_line_error_as_local(tiny_dataset, ray_cluster, tmp_path):
    data = shutil.copytree(tiny_dataset, tmp_path / "d")
    rows = [r for r in pq.read_table(data / "frames.parquet").to_pylist() if r["scene"] == 1]
    tar = data / rows[0]["shard"]
    raw = bytearray(tar.read_bytes())
    for r in rows:  # every depth map of scene 1 zeroed: its co-visibility job fails
        raw[r["depth_offset"]:r["depth_offset"] + r["depth_size"]] = bytes(r["depth_size"])
    tar.write_bytes(bytes(raw))
    resign_shard(data, rows[0]["shard"])  # past shard's frame check: the measure job meets it
    outputs = []
    for args in (["--executor", "local"], ["--executor", "local", "--workers", 2], ["--executor", "ray"]):
        result = run("shard", data, "--out", tmp_path / f"p{len(outputs)}", *SHARD_ARGS, *args, "--no-progress")
        assert result.exit_code == 2
        outputs.append(result.output)
    assert outputs[0] == outputs[1] == outputs[2] and len(outputs[0].strip().splitlines()) == 1
    assert f"{tar}: frame s000001_v" in outputs[0] and "bad depth" in outputs[0]

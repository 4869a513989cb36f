"""One run at a time on an output directory; a killed run's lock never blocks a resume."""

import os
import signal
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner

from cli.data import main
from nrc_data.run.lock import LOCK_NAME, DirectoryBusy, output_lock
from nrc_data.sim.planner import PlannerConfig
from nrc_data.sources.thor import collect_thor

HOLD = ("import sys, time; from nrc_data.run.lock import output_lock\n"
        "with output_lock(sys.argv[1], 'nrc-data collect'):\n"
        "    print('held', flush=True); time.sleep(60)\n")


def _holder(root):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(root)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_is_refused_naming_the_directory_and_its_holder(tmp_path):
    proc = _holder(tmp_path / "out")
    try:
        with pytest.raises(DirectoryBusy) as e:
            with output_lock(tmp_path / "out", "nrc-data shard"):
                pass
        message = str(e.value)
        assert str(tmp_path / "out") in message and "nrc-data collect" in message
        assert f"pid {proc.pid}" in message and "\n" not in message
    finally:
        proc.kill()
        proc.wait()


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    proc = _holder(tmp_path / "out")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with output_lock(tmp_path / "out", "nrc-data collect"):  # at once: the kernel dropped it
        pass


HOLD_WITH_CHILD = ("import os, sys, time; from nrc_data.run.lock import output_lock\n"
                   "with output_lock(sys.argv[1], 'nrc-model train'):\n"
                   "    if os.fork() == 0:\n"  # as a DataLoader worker is forked: it outlives a killed parent a while
                   "        time.sleep(60); os._exit(0)\n"
                   "    print('held', flush=True); time.sleep(60)\n")


def test_a_killed_holder_leaves_no_lock_behind_in_the_children_it_forked(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", HOLD_WITH_CHILD, str(tmp_path / "out")], stdout=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        with output_lock(tmp_path / "out", "nrc-model train"):  # at once, its forked child still running
            pass
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the child


def test_the_lock_file_is_empty_once_a_run_ends(tmp_path):
    with output_lock(tmp_path / "out", "nrc-data collect"):
        assert b"nrc-data collect" in (tmp_path / "out" / LOCK_NAME).read_bytes()
    assert (tmp_path / "out" / LOCK_NAME).read_bytes() == b""


def test_runs_one_after_another_share_the_directory(tmp_path):
    for _ in range(2):
        with output_lock(tmp_path / "out", "nrc-model train"):
            time.sleep(0.01)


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
    proc = _holder(out)
    try:
        result = CliRunner().invoke(main, [str(a) for a in args])
        lines = result.output.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1, result.output
        assert str(out) in lines[0] and "in use by another run" in lines[0]
        assert [p.name for p in out.iterdir()] == [LOCK_NAME]  # nothing claimed, cleaned or written
    finally:
        proc.kill()
        proc.wait()


def test_thor_collection_refuses_a_held_directory(tmp_path):
    proc = _holder(tmp_path / "out")
    try:
        with pytest.raises(DirectoryBusy):  # before the controller is touched: None would fail
            collect_thor(None, tmp_path / "out", ["FloorPlan1"], 1, 2, PlannerConfig())
    finally:
        proc.kill()
        proc.wait()

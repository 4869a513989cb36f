"""One run at a time on an output directory (run/lock.py); a killed run's lock never blocks a
resume. That every command takes it: tests/cli/test_output_locks.py."""

import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import lock_holder

from nrc_data.run.lock import LOCK_NAME, DirectoryBusy, output_lock


def test_a_second_run_is_refused_naming_the_directory_and_its_holder(tmp_path):
    proc = lock_holder(tmp_path / "out")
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
    proc = lock_holder(tmp_path / "out")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with output_lock(tmp_path / "out", "nrc-data collect"):  # at once: the kernel dropped it
        pass


HOLD_WITH_CHILD = ("import os, sys, time; from nrc_data.run.lock import output_lock\n"
                   "with output_lock(sys.argv[1], 'nrc-model train'):\n"
                   "    if os.fork() == 0:\n"  # as a DataLoader worker is forked: it outlives a killed parent a while
                   "        os.write(1, b'child\\n'); time.sleep(60); os._exit(0)\n"  # one write each: lines never mix
                   "    os.write(1, b'held\\n'); time.sleep(60)\n")


def test_a_killed_holder_leaves_no_lock_behind_in_the_children_it_forked(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", HOLD_WITH_CHILD, str(tmp_path / "out")], stdout=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        # both running: the child past fork (where it closes its copy), however late it was scheduled
        assert {proc.stdout.readline().strip() for _ in range(2)} == {"held", "child"}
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

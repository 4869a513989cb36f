"""A disk that fills while a command writes: one line naming the file being written (was
"[Errno 28] No space left on device", naming none), exit status 2, nothing left half-written.

The disk fills for the files of one kind only (a shard, an image): fsync, which every atomic
write ends with, fails with ENOSPC for a descriptor open on such a file's temporary."""

import errno
import os
import re
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import COLLECT_ARGS

from cli.data import main as nrc_data
from cli.model import main as nrc_model

if not os.path.isdir("/proc/self/fd"):
    pytest.skip("needs /proc/self/fd to tell the file an fsync flushes", allow_module_level=True)

# command: (its CLI, its arguments but --out (from a fixture getter), the kind of file the disk fills on)
COMMANDS = {
    "collect": (nrc_data, lambda f: ["collect", *COLLECT_ARGS, "--no-progress"], ".tar"),
    "shard": (nrc_data, lambda f: ["shard", f("tiny_dataset"), "--no-progress"], ".tar"),
    "merge": (nrc_data, lambda f: ["merge", f("tiny_dataset")], ".tar"),
    "ingest": (nrc_data, lambda f: ["ingest", f("exported"), "--format", "transforms-json", "--no-progress"], ".tar"),
    "export": (nrc_data, lambda f: ["export", f("tiny_dataset"), "--format", "transforms-json", "--scene", 0,
                                    "--video", 0], ".jpg"),
    "segment": (nrc_model, lambda f: ["segment", "--checkpoint", f("tiny_checkpoint"), "--frames", f("tiny_dataset"),
                                      "--max-frames", 2, "--no-progress"], ".png"),
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_full_disk_names_the_file_being_written(command, request, tmp_path, monkeypatch):
    cli, args, suffix = COMMANDS[command]
    args = [str(a) for a in args(request.getfixturevalue)]  # the fixtures first: they write to disk themselves
    real_fsync = os.fsync

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(suffix + ".tmp"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, [*args, "--out", str(out)])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    written = re.search(r"error: \[Errno 28\] No space left on device: '(.+)'$", lines[0])
    assert written, lines[0]
    path = Path(written.group(1))
    assert path.suffix == suffix and not path.name.startswith(".") and out in path.parents  # the file, not its temporary
    assert not path.exists() and not list(out.rglob(f"*{suffix}.tmp"))

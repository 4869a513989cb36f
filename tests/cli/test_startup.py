"""Ctrl-C while nrc-data or nrc-model starts (their modules importing numpy, pyarrow, OpenCV and
the library): exit status 130 and one line, not a KeyboardInterrupt traceback."""

import os
import signal
import subprocess
import sys

import pytest
from conftest import ROOT

IMPORT_TIME = "import time:"  # -X importtime's lines: each says a module finished importing


@pytest.mark.parametrize("module, prog", [("cli.data", "nrc-data"), ("cli.model", "nrc-model")])
def test_ctrl_c_while_the_modules_import_is_exit_130_and_one_line(module, prog):
    # The child reports each import as it finishes: Ctrl-C comes once click is imported (the
    # entry module's first statement has run), long before the last import (numpy's, pyarrow's).
    # It takes Ctrl-C as Python does, whatever the runner inherited (a background job ignores it).
    proc = subprocess.Popen([sys.executable, "-X", "importtime", "-c", f"from {module} import main; main()", "--help"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        for line in proc.stderr:
            if line.split("|")[-1].strip() == "click":
                proc.send_signal(signal.SIGINT)
                break
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    lines = [line for line in err.splitlines() if not line.startswith(IMPORT_TIME)]
    assert (proc.returncode, lines, out) == (130, [f"{prog}: interrupted while starting; nothing was done"], "")

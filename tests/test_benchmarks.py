"""The benchmark scripts refuse bad options in one line, before making any data."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("script, args", [("loader.py", ["--rounds", "0"]), ("loader.py", ["--batches", "-1"]),
                                          ("loader_breakdown.py", ["--rounds", "0"])])
def test_a_bad_count_is_a_one_line_error(script, args):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True,
                            text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0 and result.stdout == ""
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and "at least 1" in result.stderr

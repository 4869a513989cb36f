"""cli/common.py's progress bars: a bar on a terminal, a bounded number of short lines in a log."""

import io
import sys

from cli import common
from cli.common import ProgressBar


class Terminal(io.StringIO):
    def isatty(self):
        return True


def run_bar(monkeypatch, stream, counts, total, **figures):
    monkeypatch.setattr(sys, "stderr", stream)
    bar = ProgressBar("collect", "frame")
    for done in counts:
        bar(done, total, **figures)
    bar.close()
    return stream.getvalue()


def test_off_a_terminal_a_line_every_five_percent_whatever_the_count(monkeypatch):
    text = run_bar(monkeypatch, io.StringIO(), range(1, 100001), 100000, loss="0.0123")
    lines = text.split("\n")[:-1]
    assert "\r" not in text and len(lines) == 21  # the first count, then every 5 %
    assert lines[0].startswith("collect: 1/100000 frames (0%), ") and lines[-1].startswith("collect: 100000/100000 frames (100%), ")
    assert lines[-1].endswith(", loss 0.0123") and max(map(len, lines)) < 60


def test_off_a_terminal_a_slow_run_prints_every_ten_seconds_and_its_last_state(monkeypatch):
    clock = iter(range(0, 10000, 11))  # each count 11 s after the last
    monkeypatch.setattr(common.time, "monotonic", lambda: next(clock))
    lines = run_bar(monkeypatch, io.StringIO(), [1, 2, 3], 1000).split("\n")[:-1]
    assert [line.split(",")[0] for line in lines] == ["collect: 1/1000 frames (0%)", "collect: 2/1000 frames (0%)",
                                                      "collect: 3/1000 frames (0%)"]
    monkeypatch.undo()
    lines = run_bar(monkeypatch, io.StringIO(), [1, 2, 3], 1000).split("\n")[:-1]  # fast: the first, and at close the last
    assert [line.split(",")[0] for line in lines] == ["collect: 1/1000 frames (0%)", "collect: 3/1000 frames (0%)"]


def test_on_a_terminal_a_tqdm_bar(monkeypatch):
    text = run_bar(monkeypatch, Terminal(), range(1, 11), 10)
    assert "\r" in text and "10/10" in text

"""The order of a capture's frames where its files' names give it.

*Sorted* order is the names' order as text (Python's ``sorted``): ``10.png`` before ``2.png``.
*Natural* order compares the names' digit runs as numbers: ``2.png`` before ``10.png``. It is
the sorted order of the names with their numbers zero-padded to one width, so for zero-padded
names the two orders are the same.

Every import puts a video's frames in natural order (``in_video_order``): the time order of a
video's numbered frames, which window pairing follows. Formats that match cameras to files by
name (COLMAP, transforms.json, rgbd-folder, ScanNet) get each file its camera whatever the
order.
"""

from __future__ import annotations

import re

_TOKEN = re.compile(r"[0-9]+|[^0-9]")  # a run of ASCII digits, or one other character
_DIGIT = ord("0")


def natural_key(name: str) -> tuple:
    """Sort key of natural order: per character (its code point, 0), per digit run (the code
    point of "0", its number), then the name itself (``01`` and ``1`` tie on the number). A
    digit run thus sorts against a character as a digit does: natural order differs from
    sorted order only where two numbers of different widths meet."""
    tokens = tuple((_DIGIT, int(t)) if "0" <= t[0] <= "9" else (ord(t), 0) for t in _TOKEN.findall(name))
    return tokens, name


def in_video_order(views: list) -> list:
    """A video's views (CameraView) in natural order of their names."""
    return sorted(views, key=lambda v: natural_key(v.name))

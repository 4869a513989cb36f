"""The order of a capture's frames where its files' names give it.

*Sorted* order is the names' order as text (Python's ``sorted``, as IDR/NeuS's and LLFF's own
loaders list their files): ``10.png`` before ``2.png``. *Natural* order compares the names'
digit runs as numbers: ``2.png`` before ``10.png``. It is the sorted order of the names with
their numbers zero-padded to one width, so for zero-padded names the two orders are the same.

Every import puts a video's frames in natural order (``in_video_order``): the time order of a
video's numbered frames, which window pairing follows. Formats that match cameras to files by
name (COLMAP, transforms.json, rgbd-folder, ScanNet) get each file its camera whatever the
order. Formats that match cameras to files by position (IDR's ``world_mat_i``, LLFF's
``poses_bounds.npy`` rows) cannot tell which order their cameras follow where the two orders
differ: such an import is refused unless `frame_order` says (``in_camera_order``).
"""

from __future__ import annotations

import re
from pathlib import Path

from nrc_data.sources.imports import IngestError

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


def in_camera_order(files: list[Path], root: Path, order: str | None, matched: str, tools: str) -> list[Path]:
    """``files`` in the order the cameras matched to them by position follow: ``order``
    ("natural" or "sorted"), or, None, the one order where both are the same; IngestError
    naming two files that swap where they differ. ``matched`` says what is matched to the
    files by position, ``tools`` which tools list the files in sorted order (for the message)."""
    by_name = sorted(files, key=lambda p: p.name)
    if order == "sorted":
        return by_name
    by_number = sorted(files, key=lambda p: natural_key(p.name))
    if order == "natural" or by_number == by_name:
        return by_number
    later, earlier = _swap(by_name)
    raise IngestError(f"{root}: {later.relative_to(root).as_posix()} comes before "
                      f"{earlier.relative_to(root).as_posix()} in sorted order but after it in natural order, and "
                      f"{matched} by position; pass `frame_order` natural (cameras numbered by the number in the "
                      f"name, as the README recommends) or `frame_order` sorted (as {tools} list them)")


def _swap(by_name: list[Path]) -> tuple[Path, Path]:
    """Two files of the sorted list whose natural order is the other way round: the first
    file natural order puts before its predecessor, and the earliest file it puts it before."""
    keys = [natural_key(p.name) for p in by_name]
    j = next(j for j in range(1, len(keys)) if keys[j] < keys[j - 1])
    i = next(i for i in range(j) if keys[i] > keys[j])
    return by_name[i], by_name[j]

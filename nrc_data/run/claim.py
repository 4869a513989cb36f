"""Claiming an output directory: tying it to what its contents are made from.

Every command that writes a dataset records, before its first output, what that output depends
on (a generator's arguments, a pair config and its source). The same command again finds the
same claim and resumes; one with other arguments is refused once any output is finished, and
replaces the claim of a run that finished nothing. A directory holding another command's output
without a claim is refused, never overwritten.

An output written whole instead (an export, a segmentation) is marked by a file written
first: a rerun clears the folder it marked (``clear_marked_output``), and refuses any other.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

from .errors import DatasetError
from .fileio import parse_json, read_json, write_json_atomic
from .lock import LOCK_NAME


def claim_output(root: Path, record: Path, want: dict, started: Callable[[], bool],
                 foreign: Callable[[], str | None], mismatch: Callable[[dict], str],
                 release: Callable[[], None] = lambda: None) -> None:
    """Tie the output directory ``root`` to ``want``, kept in the JSON file ``record``.

    ``started()``: whether output made under the present claim is finished (then another claim
    is refused with ``mismatch(have)``, else ``release()`` clears what the old claim left);
    ``foreign()``: what the directory holds that no claim covers (then refused), or None."""
    have = read_json(record) if record.is_file() else None
    if have == want:
        return
    if have is None:
        holds = foreign()
        if holds is not None:
            raise DatasetError(f"{root}: {holds}")
    elif started():
        raise DatasetError(f"{root}: {mismatch(have)}")
    else:
        release()
    write_json_atomic(record, want)


def clear_marked_output(root: Path, marker: str, what: str, last: str) -> None:
    """Ready ``root`` for an output written whole (not resumed): empty it of an older one, marked
    by its file ``marker`` (finished or interrupted), ``last`` (whose presence says it is
    complete) removed first so that a half-cleared folder never passes for one; DatasetError
    naming what it holds if it holds anything else, which is never touched. The lock file stays."""
    entries = sorted(p.name for p in root.iterdir() if p.name != LOCK_NAME) if root.is_dir() else []
    if not entries:
        return
    if marker not in entries:
        listed = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise DatasetError(f"{root}: not empty and not {what} (holds {listed}); use an empty or new folder")
    (root / last).unlink(missing_ok=True)
    for name in entries:
        if name not in (marker, last):
            path = root / name
            shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()


DATASET_KINDS = {"frames": "a frame dataset", "pairs": "a pair dataset"}


def dataset_kind(root: Path) -> str | None:
    """What the dataset directory ``root`` is, by its manifest, in words ("a pair dataset"), for
    a message refusing it; None without a manifest.json."""
    manifest = root / "manifest.json"
    if not manifest.is_file():
        return None
    try:
        kind = parse_json(manifest.read_bytes(), str(manifest)).get("kind")
    except (ValueError, AttributeError):
        return "a manifest.json that is not a dataset's"
    return DATASET_KINDS.get(kind, f"a dataset of kind {kind!r}")

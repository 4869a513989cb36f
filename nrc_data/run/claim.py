"""Claiming an output directory: tying it to what its contents are made from.

Every command that writes a dataset records, before its first output, what that output depends
on (a generator's arguments, a pair config and its source). The same command again finds the
same claim and resumes; one with other arguments is refused once any output is finished, and
replaces the claim of a run that finished nothing. A directory holding another command's output
without a claim is refused, never overwritten.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from .errors import DatasetError
from .fileio import write_json_atomic


def claim_output(root: Path, record: Path, want: dict, started: Callable[[], bool],
                 foreign: Callable[[], str | None], mismatch: Callable[[dict], str],
                 release: Callable[[], None] = lambda: None) -> None:
    """Tie the output directory ``root`` to ``want``, kept in the JSON file ``record``.

    ``started()``: whether output made under the present claim is finished (then another claim
    is refused with ``mismatch(have)``, else ``release()`` clears what the old claim left);
    ``foreign()``: what the directory holds that no claim covers (then refused), or None."""
    have = json.loads(record.read_text()) if record.is_file() else None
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

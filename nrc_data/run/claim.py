"""Claiming an output directory: tying it to what its contents are made from.

Every command that writes a dataset records, before its first output, what that output depends
on (a generator's arguments, a pair config and its source). The same command again finds the
same claim and resumes; one with other arguments is refused once any output is finished, and
replaces the claim of a run that finished nothing. A directory holding another command's output
without a claim is refused, never overwritten.

An output written whole instead (an export, a segmentation) is marked by a file written
first, listing the files it writes: a rerun removes those (``replace_marked_output``), and
refuses a folder holding anything else.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath
from typing import Callable

from .errors import DatasetError
from .fileio import read_json, temp_path, write_json_atomic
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


def replace_marked_output(root: Path, marker: str, what: str, files: list[str], last: str, record: dict) -> None:
    """Ready ``root`` for an output written whole (not resumed): ``files``, paths relative to
    ``root``, ``last`` among them (written last: its presence says the output is complete).

    An older output there, marked by its file ``marker`` (finished or interrupted), goes: the
    files its marker lists and their temporaries, ``last`` first so that a half-cleared folder
    never passes for complete, then the folders they leave empty. Then ``marker`` is written
    with ``record`` and ``files``. DatasetError naming ``root`` and what it holds if it holds
    anything else (an unmarked folder's files; a file or folder beside an older output's),
    which is never touched. The lock file stays."""
    mine = {LOCK_NAME, marker, temp_path(Path(marker)).name}
    entries = sorted(p.name for p in root.iterdir() if p.name not in mine) if root.is_dir() else []
    if entries and not (root / marker).is_file():
        listed = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise DatasetError(f"{root}: not empty and not {what} (holds {listed}); use an empty or new folder")
    if (root / marker).is_file():
        older = _listed_files(root / marker, what)
        stranger = _first_stranger(root, root, older | mine | {temp_path(Path(f)).as_posix() for f in older},
                                   {parent.as_posix() for f in older for parent in PurePosixPath(f).parents})
        if stranger is not None:
            raise DatasetError(f"{root}: holds {stranger}, which is no file of {what}; move it, or use an empty "
                               "or new folder")
        _remove_listed(root, sorted(older, key=lambda f: f != last))
    write_json_atomic(root / marker, {**record, "files": sorted(files)})


def _listed_files(marker: Path, what: str) -> set[str]:
    """The files the marker of an older output lists; DatasetError where it lists none (an older
    nrc's marker) or one outside its folder."""
    doc = read_json(marker)
    files = doc.get("files") if isinstance(doc, dict) else None
    if not isinstance(files, list):
        raise DatasetError(f"{marker}: lists no files (written by an older nrc?), so {what} in {marker.parent} "
                           "cannot be told from other files; remove it yourself, or use an empty or new folder")
    for f in files:
        path = PurePosixPath(f) if isinstance(f, str) else None
        if path is None or path.is_absolute() or ".." in path.parts or path.as_posix() != f or f in ("", "."):
            raise DatasetError(f"{marker}: lists {f!r}, not a path inside its folder; remove the folder yourself, "
                               "or use an empty or new folder")
    return set(files)


def _first_stranger(root: Path, folder: Path, files: set[str], folders: set[str]) -> str | None:
    """The first entry under ``folder`` (a path relative to ``root``, in sorted order, depth
    first) that is none of ``files`` and leads to none of them (a real folder among ``folders``)."""
    for entry in sorted(folder.iterdir()):
        name = entry.relative_to(root).as_posix()
        real_folder = entry.is_dir() and not entry.is_symlink()
        if real_folder and name in folders:
            found = _first_stranger(root, entry, files, folders)
            if found is not None:
                return found
        elif real_folder or name not in files:
            return name + "/" if real_folder else name
    return None


def _remove_listed(root: Path, files: list[str]) -> None:
    """Remove ``files`` (and their temporaries), in order, then the folders that held them, the
    deepest first, where they are left empty."""
    for f in files:
        for path in (root / f, temp_path(root / f)):
            path.unlink(missing_ok=True)
    folders = {parent for f in files for parent in PurePosixPath(f).parents if parent.parts}
    for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
        path = root / folder
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()

"""File helpers: atomic writes, checksums, canonical JSON.

Writes go to a hidden temporary file beside the target, then a rename: a reader (or a resumed
run) never sees a half-written file under its final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

from .errors import DatasetError


def temp_path(path: Path) -> Path:
    """The temporary name used while ``path`` is being written (hidden, same directory)."""
    return path.with_name(f".{path.name}.tmp")


def make_folder(path: Path) -> None:
    """Create the folder ``path`` and its parents if need be; DatasetError naming the one that
    is a file or a dangling symlink (mkdir's "[Errno 17] File exists" named no fault)."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        _no_file_among((path, *path.parents))
        raise


def check_file_target(path: Path) -> None:
    """DatasetError unless a file can be written at ``path``: it is no folder and no folder
    above it is a file or a dangling symlink. For a result written at the end of a long run,
    checked before it."""
    path = Path(path)
    if path.is_dir():
        raise DatasetError(f"{path}: is a folder, not a file")
    _no_file_among(path.parents)


def _no_file_among(folders) -> None:
    for p in folders:
        if p.is_symlink() and not p.exists():
            raise DatasetError(f"{p}: a symlink to {os.readlink(p)}, which does not exist; make that folder, or "
                               "use another")
        if p.exists() and not p.is_dir():
            raise DatasetError(f"{p}: is a file, not a folder")


@contextlib.contextmanager
def atomic_path(path: Path):
    """Yield a temporary path to write; on success it is fsynced and renamed to ``path``. An
    OSError in the block that names no file, or the temporary one, names ``path`` (a full disk
    was "[Errno 28] No space left on device", naming nothing)."""
    path = Path(path)
    make_folder(path.parent)
    tmp = temp_path(path)
    try:
        with naming(path, tmp):
            yield tmp
            fsync_path(tmp)
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def naming(path: Path, *aliases: Path):
    """Re-raise an OSError of the block that names no file (a write's, an fsync's: ENOSPC, EIO),
    or one of ``aliases``, as the same error naming ``path``, the file being written."""
    try:
        yield
    except OSError as e:
        named = e.filename is not None and os.fspath(e.filename) not in {os.fspath(a) for a in aliases}
        if e.errno is None or named:
            raise
        raise OSError(e.errno, e.strerror, os.fspath(path)) from e  # its errno's subclass, as os raises it


def fsync_path(path: Path) -> None:
    """Flush a file's data to disk (an error names ``path``: the flush may run on another thread,
    inside another file's atomic_path)."""
    with naming(path), open(path, "rb+") as f:
        os.fsync(f.fileno())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def dumps_json(obj) -> str:
    """Canonical JSON for files whose bytes must not depend on anything but their content."""
    return json.dumps(obj, indent=1, sort_keys=True) + "\n"


def write_json_atomic(path: Path, obj) -> None:
    write_bytes_atomic(path, dumps_json(obj).encode())


def loads_json(data: bytes | str):
    """The JSON value in ``data``: the one reader of every JSON the tool reads (a file, a record
    in a shard, a parquet file's metadata). ValueError saying why for anything that does not
    parse, however pathological: bad UTF-8 or syntax, nesting too deep for the parser, an integer
    too long to convert (json's own errors: a RecursionError, a ValueError naming no file)."""
    try:
        return json.loads(data)  # bad UTF-8, bad syntax, too many digits: ValueErrors already
    except RecursionError:
        raise ValueError("nested too deeply") from None


def parse_json(data: bytes | str, failure: str):
    """``loads_json(data)``; ValueError ``failure`` (naming the file, or the file and its line)
    and the reason for anything that does not parse."""
    try:
        return loads_json(data)
    except ValueError as e:
        raise ValueError(f"{failure} ({e})") from None


def read_json(path: Path, what: str = "JSON file"):
    """The JSON value in the file at ``path``; ValueError naming it (``what`` it should be) if it
    does not parse."""
    return parse_json(Path(path).read_bytes(), f"{path}: not a readable {what}")


def read_json_object(path: Path, keys: tuple[str, ...], writer: str) -> dict:
    """The JSON object in ``path``, a result file the command ``writer`` wrote; ValueError
    naming the file if it is not JSON, not an object, or lacks one of ``keys``."""
    path = Path(path)
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a JSON object")
    missing = [key for key in keys if key not in doc]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)} (written by an older {writer}, or not by it; run it again)")
    return doc


def remove_stale_temps(directory: Path) -> int:
    """Delete temporary files an interrupted run left in ``directory``; return how many."""
    n = 0
    if directory.is_dir():
        for p in directory.glob(".*.tmp"):
            p.unlink()
            n += 1
    return n


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()

"""A dataset's manifest and Parquet index, loaded and checked against the contract."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import parse_json, sha256_file

from . import schemas


def load_manifest(root: Path, kind: str | None = None) -> dict:
    """Read and validate ``root/manifest.json``; DatasetError with a one-line reason otherwise."""
    root = Path(root)
    path = root / "manifest.json"
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset directory")
    if not path.is_file():
        raise DatasetError(f"{path}: missing: {root} is not an nrc dataset (or its run has not finished)")
    return parse_manifest(path.read_bytes(), str(path), kind)


def parse_manifest(data: bytes, where: str, kind: str | None = None) -> dict:
    """The manifest in ``data`` (the file ``where``: a path, a URL), validated; DatasetError
    with a one-line reason otherwise."""
    try:
        manifest = parse_json(data, f"{where}: not valid JSON")
    except ValueError as e:  # however it fails to parse, one line naming the file
        raise DatasetError(str(e)) from None
    schemas.validate(manifest, "manifest", where=where)
    if kind is not None and manifest["kind"] != kind:
        raise DatasetError(f"{where}: a {manifest['kind']} dataset, expected a {kind} dataset")
    return manifest


def load_index(root: Path, manifest: dict) -> pa.Table:
    """The dataset's Parquet index, checked against the manifest's sha256 and the contract's
    schema; DatasetError naming the file otherwise."""
    path = Path(root) / manifest["index"]["path"]
    if not path.is_file():
        raise DatasetError(f"{path}: missing (listed in {Path(root) / 'manifest.json'})")
    if sha256_file(path) != manifest["index"]["sha256"]:
        raise DatasetError(f"{path}: sha256 differs from the manifest's; run nrc-data verify {root}")
    table = pq.read_table(path)
    schemas.check_index_schema(table.schema, manifest["kind"], str(path))
    return table


def parse_index(data: bytes, manifest: dict, where: str) -> pa.Table:
    """The Parquet index in ``data`` (the file ``where``: a remote dataset's), checked as
    ``load_index`` checks a file."""
    if hashlib.sha256(data).hexdigest() != manifest["index"]["sha256"]:
        raise DatasetError(f"{where}: sha256 differs from its manifest's: the index changed since its manifest was "
                           "written")
    table = pq.read_table(pa.BufferReader(data))
    schemas.check_index_schema(table.schema, manifest["kind"], where)
    return table


def scene_ranges(scenes: Iterable[int]) -> list[list[int]]:
    """Sorted scene ids as disjoint half-open [start, stop) ranges."""
    ranges: list[list[int]] = []
    for s in sorted(set(scenes)):
        if ranges and ranges[-1][1] == s:
            ranges[-1][1] = s + 1
        else:
            ranges.append([s, s + 1])
    return ranges


def scene_names(manifest: dict) -> dict[int, str] | None:
    """An import's source name of each scene (its frame manifest's ``sources``, schema version
    2); None for a dataset without them (collected, or version 1)."""
    if "sources" not in manifest:
        return None
    return {int(scene): source["name"] for scene, source in manifest["sources"].items()}

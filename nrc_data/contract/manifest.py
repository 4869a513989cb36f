"""A dataset's files, its manifest and Parquet index, loaded and checked against the contract.

A dataset directory holds its manifest (``MANIFEST``) and its index (``INDEX_NAMES`` by kind)
at its root; every reader and writer names them from here.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import parse_json, sha256_file

from . import schemas
from .fields import unread_version

MANIFEST = "manifest.json"  # every dataset's manifest, at its root
INDEX_NAMES = {"frames": "frames.parquet", "pairs": "pairs.parquet"}  # each kind's Parquet index, at its root
DATASET_KINDS = {"frames": "a frame dataset", "pairs": "a pair dataset"}  # the manifest's kinds, in words

# The settings a pair manifest's config records only where they are not these defaults (they
# came after schema 1's settings: window pairings made as before keep their bytes); a reader
# takes an absent one as its default (``pair_setting``). They are ShardConfig's defaults.
PAIR_CONFIG_DEFAULTS = {"pairing": "window", "frame_step": 1, "min_baseline": None}


def load_manifest(root: Path, kind: str | None = None) -> dict:
    """Read and validate ``root``'s MANIFEST; DatasetError with a one-line reason otherwise."""
    root = Path(root)
    path = root / MANIFEST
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
    problem = unread_version(manifest)
    if problem:  # before the schema, whose enum says less
        raise DatasetError(f"{where}: {problem}")
    schemas.validate(manifest, "manifest", where=where)
    if kind is not None and manifest["kind"] != kind:
        raise DatasetError(f"{where}: a {manifest['kind']} dataset, expected a {kind} dataset")
    return manifest


def load_index(root: Path, manifest: dict) -> pa.Table:
    """The dataset's Parquet index, checked against the manifest's sha256 and the contract's
    schema; DatasetError naming the file otherwise."""
    path = Path(root) / manifest["index"]["path"]
    if not path.is_file():
        raise DatasetError(f"{path}: missing (listed in {Path(root) / MANIFEST})")
    if sha256_file(path) != manifest["index"]["sha256"]:
        raise DatasetError(f"{path}: sha256 differs from the manifest's; run nrc-data verify {root}")
    table = pq.read_table(path)
    schemas.check_index_schema(table.schema, manifest["kind"], str(path))
    return table


def refuse_unposed(root: Path, manifest: dict, needs: str) -> None:
    """DatasetError naming ``root`` where its frame manifest counts frames without a pose
    (schema 3's ``counts.unposed``), for a command that ``needs`` poses (says why, in words)."""
    unposed = manifest.get("counts", {}).get("unposed", 0)
    if unposed:
        raise DatasetError(f"{root}: {unposed} of its {manifest['counts']['frames']} frames have no pose (an import "
                           f"of single images, such as NYU Depth v2): {needs}")


def pair_setting(config: dict, name: str):
    """A pair manifest config's setting ``name`` (one of PAIR_CONFIG_DEFAULTS), its default where
    the config records none."""
    return config.get(name, PAIR_CONFIG_DEFAULTS[name])


def dataset_kind(root: Path) -> str | None:
    """What the dataset directory ``root`` is, by its manifest, in words ("a pair dataset"), for
    a message refusing it; None without a MANIFEST."""
    manifest = Path(root) / MANIFEST
    if not manifest.is_file():
        return None
    try:
        kind = parse_json(manifest.read_bytes(), str(manifest)).get("kind")
    except (ValueError, AttributeError):
        return f"a {MANIFEST} that is not a dataset's"
    return DATASET_KINDS.get(kind, f"a dataset of kind {kind!r}")
def parse_index(data: bytes, manifest: dict, where: str, sha256: str | None = None) -> pa.Table:
    """The Parquet index in ``data`` (the file ``where``: a remote dataset's), checked as
    ``load_index`` checks a file; ``sha256``: the data's, where the caller has it."""
    if (sha256 or hashlib.sha256(data).hexdigest()) != manifest["index"]["sha256"]:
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

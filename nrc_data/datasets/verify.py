"""``nrc-data verify``: check a dataset against its manifest, its index and the schemas.

Every shard: present, its size and sha256 as listed, its tar well formed, its samples as many
as listed, each sample's fields complete and its json record valid (a frame's instances of
classes the manifest's class table names alike), and each index row pointing at exactly the
bytes of its field; with ``decode``, every field decoded by its codec to the record's size and
the field's channels, inst.png's ids the record's instances, a unit-vector field's (normals')
lengths 1; the manifest's own figures (counts, scene ranges, settings) against the index
(``manifest_check``). Problems are collected, one line each, naming the file and what is
wrong. Without a readable index, the shards are checked on their own and the index's problem
is one line (not one per sample).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow.parquet as pq

from nrc_data.contract import schemas
from nrc_data.contract.fields import (
    FIELDS,
    INST,
    RECORD,
    RGB,
    SIDES,
    Field,
    field_of_member,
    frame_key,
    frame_members,
    pair_key,
    pair_members,
)
from nrc_data.contract.manifest import MANIFEST, load_manifest
from nrc_data.contract.manifest_check import IndexFigures, manifest_problems
from nrc_data.contract.records import from_stored
from nrc_data.contract.tar import TarFormatError, iter_samples_in
from nrc_data.geometry.camera import check_pinhole, rigid_mask
from nrc_data.run.executor import LocalExecutor, check_workers
from nrc_data.run.fileio import loads_json, sha256_file

FRAME_MEMBERS, PAIR_MEMBERS = frame_members(), pair_members()


@dataclass
class Report:
    kind: str
    shards: int = 0
    samples: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def verify(root: Path, workers: int = 1, decode: bool = False) -> Report:
    """Verify the frame or pair dataset at ``root``; DatasetError if it is not a dataset.

    The index is read one shard's rows at a time, and at most two shards per worker wait to be
    checked, so memory does not grow with the dataset."""
    check_workers(workers)
    root = Path(root)
    manifest = load_manifest(root)
    kind = manifest["kind"]
    report = Report(kind, shards=len(manifest["shards"]))
    entries = {e["path"]: e for e in manifest["shards"]}
    index_problems: list[str] = []
    results: dict[str, tuple[int, list[str]]] = {}

    figures = IndexFigures(manifest)

    classes = manifest.get("classes", {})

    def jobs():
        seen = set()
        for shard, rows in _index_rows_by_shard(root, manifest, index_problems, figures):
            if shard in seen:
                index_problems.append(f"{root / manifest['index']['path']}: the rows of {shard} are not together")
            elif shard not in entries:
                index_problems.append(f"{root / manifest['index']['path']}: rows point at {shard}, which the "
                                      "manifest does not list")
            else:
                yield str(root), kind, entries[shard], rows, decode, classes
            seen.add(shard)
        for path, entry in entries.items():
            if path not in seen:  # no rows in a whole index; an index missing or unreadable says nothing (None)
                yield str(root), kind, entry, [] if figures.complete else None, decode, classes

    LocalExecutor(workers).map(_check_shard, jobs(), lambda result: results.__setitem__(*result))
    report.problems.extend(index_problems)
    if figures.complete:  # the figures of a whole, readable index
        report.problems.extend(manifest_problems(manifest, figures, str(root / MANIFEST)))
    for path in entries:
        samples, problems = results[path]
        report.samples += samples
        report.problems.extend(problems)
    listed = set(entries)
    for tar in sorted(root.glob(SHARD_GLOB[kind])):
        if tar.relative_to(root).as_posix() not in listed:
            report.problems.append(f"{tar}: a shard the manifest does not list")
    total_key = "frames" if kind == "frames" else "pairs"
    counted = sum(e["samples"] for e in manifest["shards"])
    if counted != manifest["counts"].get(total_key):
        report.problems.append(f"{root / MANIFEST}: counts.{total_key} is {manifest['counts'].get(total_key)} but the shards hold {counted}")
    return report


SHARD_GLOB = {"frames": "frames/*.tar", "pairs": "*/*.tar"}


def _index_rows_by_shard(root: Path, manifest: dict, problems: list[str],
                         figures: IndexFigures) -> Iterator[tuple[str, list[dict]]]:
    """(shard, its index rows) for each run of rows pointing at one shard, read one row group
    (one shard's part, as ShardStore writes the index) at a time, each group also added to
    ``figures`` (``figures.complete`` once the whole index is read); the index file's own
    problems go to ``problems`` (then no rows, or no more, come)."""
    entry = manifest["index"]
    path = root / entry["path"]
    if not path.is_file():
        problems.append(f"{path}: missing (listed in the manifest)")
        return
    if sha256_file(path) != entry["sha256"]:
        problems.append(f"{path}: sha256 differs from the manifest's (file changed or corrupt)")
    try:
        index = pq.ParquetFile(path)
        schemas.check_index_schema(index.schema_arrow, manifest["kind"], str(path))
        if index.metadata.num_rows != entry["rows"]:
            problems.append(f"{path}: {index.metadata.num_rows} rows, the manifest says {entry['rows']}")
        shard, rows = None, []
        for group in range(index.num_row_groups):  # a part's rows each (iter_batches reads ahead of use)
            table = index.read_row_group(group)
            figures.add(table)
            for row in table.to_pylist():
                if row["shard"] != shard:
                    if rows:
                        yield shard, rows
                    shard, rows = row["shard"], []
                rows.append(row)
        if rows:
            yield shard, rows
        figures.complete = True
    except (OSError, schemas.SchemaError, ValueError) as e:
        problems.append(f"{path}: unreadable index: {e}")


def _check_shard(root: str, kind: str, entry: dict, rows: list[dict] | None, decode: bool,
                 classes: dict[str, str]) -> tuple[str, tuple[int, list[str]]]:
    """(the shard's path in the manifest, (samples found, problems)); ``rows``: its index rows,
    None where the index could not be read (then the shard is checked without it)."""
    return entry["path"], _shard_problems(root, kind, entry, rows, decode, classes)


def _shard_problems(root: str, kind: str, entry: dict, rows: list[dict] | None, decode: bool,
                    classes: dict[str, str]) -> tuple[int, list[str]]:
    path = Path(root) / entry["path"]
    if not path.is_file():
        return 0, [f"{path}: missing (listed in the manifest)"]
    problems = []
    size = path.stat().st_size
    if size != entry["bytes"]:
        problems.append(f"{path}: {size} bytes, the manifest says {entry['bytes']}")
    if sha256_file(path) != entry["sha256"]:
        problems.append(f"{path}: sha256 differs from the manifest's (corrupt or changed shard)")
    try:
        samples = _read_samples(path)
    except TarFormatError as e:
        return 0, problems + [str(e)]
    if len(samples) != entry["samples"]:
        problems.append(f"{path}: {len(samples)} samples, the manifest says {entry['samples']}")
    if rows is not None and [r["key"] for r in rows] != list(samples):
        problems.append(f"{path}: the index's rows for this shard do not list its samples in order")
    rows_by_key = {r["key"]: r for r in rows or []}
    # a frame's instances are checked against the manifest's class table; a pair's records hold none of their own
    check = functools.partial(_check_frame_sample, classes=classes) if kind == "frames" else _check_pair_sample
    with open(path, "rb") as f:
        for key, members in samples.items():
            where = f"{path}: sample {key}"
            row = rows_by_key.get(key)
            sample_problems = ((rows is not None and _check_row(where, members, row))
                               or check(f, where, key, members, row, entry["path"], decode))
            problems.extend(sample_problems)
            if len(problems) > 20:
                problems.append(f"{path}: more problems not listed")
                break
    return len(samples), problems


def _read_samples(path: Path) -> dict[str, dict[str, tuple[int, int]]]:
    """key -> field -> (offset, size), in shard order; TarFormatError on a malformed tar."""
    samples: dict[str, dict[str, tuple[int, int]]] = {}
    for key, members in iter_samples_in(path.read_bytes(), str(path)):
        fields = samples.setdefault(key, {})
        for fld, offset, size in members:
            if fld in fields:
                raise TarFormatError(f"{path}: sample {key} has two {fld} members")
            fields[fld] = (offset, size)
    return samples


def _read_record(f, where: str, members: dict, schema: str) -> tuple[dict | None, list[str]]:
    f.seek(members["json"][0])
    raw = f.read(members["json"][1])
    try:
        record = loads_json(raw)
    except ValueError as e:
        return None, [f"{where}: json field is not valid JSON ({e})"]
    try:
        schemas.validate(record, schema, where=where)
    except schemas.SchemaError as e:
        return None, [str(e)]
    return record, []


def _check_frame_sample(f, where: str, key: str, members: dict, row: dict | None, shard: str, decode: bool,
                        classes: dict[str, str]) -> list[str]:
    """A frame sample's problems; ``row``: its index row (None: compared with no index)."""
    unknown = set(members) - FRAME_MEMBERS
    if unknown:
        return [f"{where}: unknown fields {sorted(unknown)}"]
    if RECORD not in members or not (set(RGB.members()) & set(members)):
        return [f"{where}: lacks its rgb or json field"]
    record, problems = _read_record(f, where, members, "frame")
    if record is None:
        return problems
    if frame_key(record["scene"], record["video"], record["t"]) != key:
        return [f"{where}: record says scene {record['scene']} video {record['video']} t {record['t']}, key disagrees"]
    pose = np.array(record["cam2world"], np.float64).ravel()  # float64: a wild value must not warn in a cast
    K = np.array(record["K"], np.float64)
    problems = [] if row is None else _row_differs(where, row, record, pose, K)
    if problems:
        return problems
    if not rigid_mask(pose)[0]:
        return [f"{where}: record's cam2world is not a rigid transform"]
    unnamed = _class_problems(where, record["instances"], classes)
    if unnamed:
        return unnamed
    try:
        check_pinhole(K)
    except ValueError as e:
        return [f"{where}: record's K: {e}"]
    if "near_far" in record and record["near_far"][0] > record["near_far"][1]:
        return [f"{where}: record's near_far {record['near_far']} has near beyond far"]
    if decode:
        names = [m for f in FIELDS.values() for m in f.members()]
        return _check_images(f, where, members, names, (record["height"], record["width"]), record["instances"])
    return []


def _row_differs(where: str, row: dict, record: dict, pose: np.ndarray, K: np.ndarray) -> list[str]:
    """A frame's index row against its record: pose, size, intrinsics."""
    with np.errstate(invalid="ignore"):
        same_pose = np.allclose(np.array(row["cam2world"], np.float64), pose, rtol=1e-6, atol=1e-6)  # the row is float32
    if not same_pose or (row["width"], row["height"]) != (record["width"], record["height"]):
        return [f"{where}: index row's pose or size differs from the record"]
    if not np.allclose([row["fx"], row["fy"], row["cx"], row["cy"]], K[[0, 1, 0, 1], [0, 1, 2, 2]], rtol=1e-9):
        return [f"{where}: index row's fx fy cx cy differ from the record's K"]
    return []


def _class_problems(where: str, instances: dict, classes: dict[str, str]) -> list[str]:
    """A frame record's instances against the manifest's class table (class id -> name)."""
    for inst, v in sorted(instances.items(), key=lambda kv: int(kv[0])):
        cid, name = str(v["class_id"]), v["class_name"]
        if cid not in classes:
            return [f"{where}: instance {inst}'s class {cid} ({name!r}) is not in the manifest's classes"]
        if classes[cid] != name:
            return [f"{where}: instance {inst}'s class {cid} is {name!r}, the manifest's classes call {cid} "
                    f"{classes[cid]!r}"]
    return []


def _check_pair_sample(f, where: str, key: str, members: dict, row: dict | None, shard: str,
                       decode: bool) -> list[str]:
    """A pair sample's problems; ``row``: its index row (None: compared with no index)."""
    unknown = set(members) - PAIR_MEMBERS
    if unknown:
        return [f"{where}: unknown fields {sorted(unknown)}"]
    src, tgt = (next((m for m in RGB.pair_members(side) if m in members), None) for side in SIDES)
    if RECORD not in members or src is None or tgt is None:
        return [f"{where}: lacks its src, tgt or json field"]
    record, problems = _read_record(f, where, members, "pair")
    if record is None:
        return problems
    if pair_key(record["pair_id"]) != key:
        return [f"{where}: record's pair_id {record['pair_id']} disagrees with the key"]
    if shard.split("/")[0] != record["split"]:
        return [f"{where}: record's split {record['split']!r} but the shard lies in {shard.split('/')[0]}/"]
    if row is not None and (row["src_key"], row["tgt_key"], row["split"]) != (record["src_key"], record["tgt_key"],
                                                                              record["split"]):
        return [f"{where}: index row's frames or split differ from the record"]
    if decode:
        shape = RGB.codec.decode(_read(f, members[src])).shape[:2]
        names = [m for f in FIELDS.values() for side in SIDES for m in f.pair_members(side)]
        return _check_images(f, where, members, names, shape, None)
    return []


def _check_row(where: str, members: dict, row: dict | None) -> list[str]:
    """The index row points at exactly each member's bytes (column = field name up to its dot)."""
    if row is None:
        return [f"{where}: no row in the index"]
    problems = []
    columns = {name.split(".")[0]: span for name, span in members.items()}
    for column, span in columns.items():
        if (row.get(f"{column}_offset"), row.get(f"{column}_size")) != span:
            problems.append(f"{where}: index row points at the wrong bytes for {column}")
    for name, value in row.items():
        if name.endswith("_offset") and value is not None and name.removesuffix("_offset") not in columns:
            problems.append(f"{where}: index lists a {name.removesuffix('_offset')} field the shard lacks")
    return problems


# How far a unit vector's stored length may be off 1: 16 bits per channel round it by at most
# ~3e-5; a wrong encoding (another scale, 8 bits) is off by far more.
UNIT_TOLERANCE = 1e-3


def _length_problem(field: Field, stored: np.ndarray) -> str | None:
    """What is wrong with the lengths of a unit-vector field's values (H, W, C) where it is
    not none (not every channel its ``zero``), or None."""
    valid = (stored != field.zero).any(-1)
    lengths = np.linalg.norm(from_stored(field, stored[valid]), axis=-1)
    off = np.abs(lengths - 1) > UNIT_TOLERANCE
    if not off.any():
        return None
    return f"{int(off.sum())} of its {int(valid.sum())} vectors are not of unit length (one is {lengths[off][0]:.4g} long)"


def _read(f, span: tuple[int, int]) -> bytes:
    f.seek(span[0])
    return f.read(span[1])


def _check_images(f, where: str, members: dict, names: list[str], shape: tuple[int, int], instances: dict | None) -> list[str]:
    """Every member in ``names`` that the sample has decodes by its field's codec to ``shape``
    (H, W) with the field's channels; inst.png's ids are the record's instances when
    ``instances`` is given."""
    try:
        for name in names:
            if name not in members:
                continue
            field = field_of_member(name)
            image = field.codec.decode(_read(f, members[name]))
            if image.shape[:2] != shape:
                return [f"{where}: {name} is {image.shape[1]}x{image.shape[0]}, expected {shape[1]}x{shape[0]}"]
            if image.shape != field.stored_shape(*shape):  # a codec decodes its own channels; a check all the same
                return [f"{where}: {name} has {image.shape[2] if image.ndim == 3 else 1} channels, expected "
                        f"{field.channels}"]
            if field.unit_length:
                problem = _length_problem(field, image)
                if problem:
                    return [f"{where}: {name}: {problem}"]
            if name in INST.members() and instances is not None:
                if set(np.unique(image).tolist()) - {0} != {int(k) for k in instances}:
                    return [f"{where}: inst.png's instance ids differ from the record's instances"]
    except ValueError as e:
        return [f"{where}: undecodable image ({e})"]
    return []

"""``nrc-data verify``: check a dataset against its manifest, its index and the schemas.

Every shard: present, its size and sha256 as listed, its tar well formed, its samples as many
as listed, each sample's fields complete and its json record valid, and each index row
pointing at exactly the bytes of its field. Problems are collected, one line each, naming the
file and what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from . import schemas
from .frames import DatasetError, decode_png16, decode_rgb, frame_key, load_manifest, sha256_file
from .tar import TarFormatError, iter_members, split_member_name

FRAME_FIELDS = {"rgb.jpg", "rgb.png", "depth.png", "inst.png", "json"}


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
    """Verify the dataset at ``root``; DatasetError if it is not a dataset at all."""
    root = Path(root)
    manifest = load_manifest(root)
    if manifest["kind"] != "frames":
        raise DatasetError(f"{root / 'manifest.json'}: verifying {manifest['kind']} datasets is not supported yet")
    report = Report(manifest["kind"], shards=len(manifest["shards"]))
    rows_by_shard = _check_index(root, manifest, report)
    jobs = [(str(root), entry, rows_by_shard.get(entry["path"], []), decode) for entry in manifest["shards"]]
    if workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            results = pool.starmap(_check_frame_shard, jobs)
    else:
        results = [_check_frame_shard(*job) for job in jobs]
    for samples, problems in results:
        report.samples += samples
        report.problems.extend(problems)
    _check_unlisted(root, manifest, report)
    counted = sum(e["samples"] for e in manifest["shards"])
    if counted != manifest["counts"]["frames"]:
        report.problems.append(f"{root / 'manifest.json'}: counts.frames is {manifest['counts']['frames']} but the shards hold {counted}")
    return report


def _check_index(root: Path, manifest: dict, report: Report) -> dict[str, list[dict]]:
    entry = manifest["index"]
    path = root / entry["path"]
    if not path.is_file():
        report.problems.append(f"{path}: missing (listed in the manifest)")
        return {}
    if sha256_file(path) != entry["sha256"]:
        report.problems.append(f"{path}: sha256 differs from the manifest's (file changed or corrupt)")
    try:
        table = pq.read_table(path)
        schemas.check_index_schema(table.schema, "frames", str(path))
    except (OSError, schemas.SchemaError, ValueError) as e:
        report.problems.append(f"{path}: unreadable index: {e}")
        return {}
    if table.num_rows != entry["rows"]:
        report.problems.append(f"{path}: {table.num_rows} rows, the manifest says {entry['rows']}")
    by_shard: dict[str, list[dict]] = {}
    for row in table.to_pylist():
        by_shard.setdefault(row["shard"], []).append(row)
    listed = {e["path"] for e in manifest["shards"]}
    for shard in sorted(set(by_shard) - listed):
        report.problems.append(f"{path}: rows point at {shard}, which the manifest does not list")
    return by_shard


def _check_unlisted(root: Path, manifest: dict, report: Report) -> None:
    listed = {e["path"] for e in manifest["shards"]}
    for tar in sorted((root / "frames").glob("*.tar")):
        rel = tar.relative_to(root).as_posix()
        if rel not in listed:
            report.problems.append(f"{tar}: a shard the manifest does not list")


def _check_frame_shard(root: str, entry: dict, rows: list[dict], decode: bool) -> tuple[int, list[str]]:
    """(samples found, problems) for one frame shard."""
    path = Path(root) / entry["path"]
    if not path.is_file():
        return 0, [f"{path}: missing (listed in the manifest)"]
    problems = []
    size = path.stat().st_size
    if size != entry["bytes"]:
        problems.append(f"{path}: {size} bytes, the manifest says {entry['bytes']}")
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            digest.update(block)
    if digest.hexdigest() != entry["sha256"]:
        problems.append(f"{path}: sha256 differs from the manifest's (corrupt or changed shard)")
    try:
        samples = _read_samples(path)
    except TarFormatError as e:
        return 0, problems + [str(e)]
    if len(samples) != entry["samples"]:
        problems.append(f"{path}: {len(samples)} samples, the manifest says {entry['samples']}")
    if [r["key"] for r in rows] != list(samples):
        problems.append(f"{path}: the index's rows for this shard do not list its samples in order")
    rows_by_key = {r["key"]: r for r in rows}
    with open(path, "rb") as f:
        for key, members in samples.items():
            problems.extend(_check_sample(f, path, key, members, rows_by_key.get(key), decode))
            if len(problems) > 20:
                problems.append(f"{path}: more problems not listed")
                break
    return len(samples), problems


def _read_samples(path: Path) -> dict[str, dict[str, tuple[int, int]]]:
    """key -> field -> (offset, size), in shard order; TarFormatError on a malformed tar."""
    samples: dict[str, dict[str, tuple[int, int]]] = {}
    with open(path, "rb") as f:
        for m in iter_members(f, str(path)):
            key, fld = split_member_name(m.name)
            fields = samples.setdefault(key, {})
            if fld in fields:
                raise TarFormatError(f"{path}: sample {key} has two {fld} members")
            fields[fld] = (m.offset, m.size)
    return samples


def _check_sample(f, path: Path, key: str, members: dict, row: dict | None, decode: bool) -> list[str]:
    where = f"{path}: sample {key}"
    unknown = set(members) - FRAME_FIELDS
    if unknown:
        return [f"{where}: unknown fields {sorted(unknown)}"]
    if "json" not in members or not ({"rgb.jpg", "rgb.png"} & set(members)):
        return [f"{where}: lacks its rgb or json field"]
    f.seek(members["json"][0])
    raw = f.read(members["json"][1])
    try:
        record = json.loads(raw)
        schemas.validate(record, "frame", where=where)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        return [f"{where}: json field is not valid JSON ({e})"]
    except schemas.SchemaError as e:
        return [str(e)]
    problems = []
    if frame_key(record["scene"], record["video"], record["t"]) != key:
        problems.append(f"{where}: record says scene {record['scene']} video {record['video']} t {record['t']}, key disagrees")
    if row is None:
        return problems + [f"{where}: no row in the index"]
    for fld, (offset, size) in members.items():
        name = "rgb" if fld.startswith("rgb.") else fld.split(".")[0]
        if (row[f"{name}_offset"], row[f"{name}_size"]) != (offset, size):
            problems.append(f"{where}: index row points at the wrong bytes for {fld}")
    for fld in ("depth", "inst"):
        if row[f"{fld}_offset"] is not None and f"{fld}.png" not in members:
            problems.append(f"{where}: index lists a {fld} field the shard lacks")
    pose = np.array(record["cam2world"], np.float32).ravel()
    if not np.allclose(np.array(row["cam2world"], np.float32), pose) or row["width"] != record["width"]:
        problems.append(f"{where}: index row's pose or size differs from the record")
    if decode:
        problems.extend(_check_images(f, where, members, record))
    return problems


def _check_images(f, where: str, members: dict, record: dict) -> list[str]:
    shape = (record["height"], record["width"])

    def read(fld):
        f.seek(members[fld][0])
        return f.read(members[fld][1])

    try:
        rgb_field = "rgb.jpg" if "rgb.jpg" in members else "rgb.png"
        if decode_rgb(read(rgb_field)).shape[:2] != shape:
            return [f"{where}: {rgb_field} is not {shape[1]}x{shape[0]}"]
        for fld in ("depth.png", "inst.png"):
            if fld in members and decode_png16(read(fld)).shape != shape:
                return [f"{where}: {fld} is not {shape[1]}x{shape[0]}"]
        if "inst.png" in members:
            ids = set(np.unique(decode_png16(read("inst.png"))).tolist()) - {0}
            if ids != {int(k) for k in record["instances"]}:
                return [f"{where}: inst.png's instance ids differ from the record's instances"]
    except ValueError as e:
        return [f"{where}: undecodable image ({e})"]
    return []

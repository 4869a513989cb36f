"""``nrc-data shard`` as a whole: check the source, claim OUT, plan, write, index and manifest."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path
from typing import Callable

from nrc_data.contract import schemas
from nrc_data.contract.fields import DEPTH, FIELDS, SCHEMA_VERSION
from nrc_data.contract.manifest import INDEX_NAMES, MANIFEST, load_manifest, refuse_unposed, scene_names
from nrc_data.contract.store import ShardStore
from nrc_data.geometry.pairs import empty_splits, no_scene_message, split_scenes
from nrc_data.run.claim import claim_output
from nrc_data.run.errors import ConfigError, DatasetError
from nrc_data.run.executor import Executor, ExecutorConfig, LocalExecutor, open_executor, tally
from nrc_data.run.fileio import sha256_file, write_json_atomic
from nrc_data.run.lock import output_lock

from .config import ShardConfig
from .index import FrameIndex
from .measure import Progress
from .plan import check_window, load_or_make_plan, plan_counts
from .write import write_shards


def check_frame_shards(data_root: Path, source: dict, run: Executor = LocalExecutor(),
                       progress: Progress | None = None) -> None:
    """DatasetError naming the first frame shard of the manifest ``source`` that is missing or
    whose bytes differ from its sha256 (a job per shard on ``run``)."""
    entries = source["shards"]
    jobs = ((str(data_root), entry["path"], entry["sha256"]) for entry in entries)
    report = progress or (lambda stage, done, total: None)
    add = tally(lambda done, total: report("check", done, total), len(entries))
    run.map(_check_frame_shard, jobs, lambda _: add(1))


def _check_frame_shard(data_root: str, rel: str, sha256: str) -> None:
    path, manifest = Path(data_root) / rel, Path(data_root) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{path}: missing (listed in {manifest})")
    if sha256_file(path) != sha256:
        raise DatasetError(f"{path}: sha256 differs from {manifest}'s (a damaged or changed frame shard); "
                           f"no pairs are made from it, see nrc-data verify {data_root}")


def shard(data_root: Path, out: Path, cfg: ShardConfig, executor: ExecutorConfig = ExecutorConfig(),
          progress: Progress | None = None, warn: Callable[[str], None] = warnings.warn) -> dict:
    """Shard the frame dataset at ``data_root`` into ``out`` (locked meanwhile: lock.DirectoryBusy
    if another run holds it), checking, measuring and writing on ``executor``; return the pair
    manifest. ``progress(step, done, total)`` per step; ``warn(line)`` for a split that gets no
    scene (a ConfigError instead with ``cfg.every_split``), and for one whose scenes give no pair."""
    data_root, out = Path(data_root), Path(out)
    source = load_manifest(data_root, kind="frames")
    refuse_unposed(data_root, source, "pairs need posed frames; evaluate such frames with nrc-model segment, "
                   "depth-order or codebook instead")
    index = FrameIndex.load(data_root, source)
    fields = _fields(cfg, index, data_root)
    check_window(index, cfg)  # bad arguments before the frame shards' check
    splits = _splits(cfg, source, index, warn)
    with output_lock(out, "nrc-data shard"):
        manifest = _shard(data_root, out, cfg, source, index, fields, splits, executor,
                          progress or (lambda stage, done, total: None))
    for name, scenes in splits.items():  # a split to train or test on that the filters left empty
        if scenes and not manifest["counts"][name]:
            warn(f"split {name}: its {len(scenes)} scene(s) give no pair that passes the filters; training or "
                 f"evaluating on it will find none")
    return manifest


def _splits(cfg: ShardConfig, source: dict, index: FrameIndex, warn: Callable[[str], None]) -> dict[str, list[int]]:
    """The scenes of each split: by source name where the frames have them (imports), else by id."""
    scenes, names = sorted({int(s) for s in index.scene}), scene_names(source)
    splits = split_scenes(scenes, dict(cfg.split), cfg.seed, names)
    empty = empty_splits(splits, dict(cfg.split))
    if empty:
        message = no_scene_message(empty, dict(cfg.split), cfg.seed, names, len(scenes))
        if cfg.every_split:
            raise ConfigError("split", f": {message}")
        warn(f"split {message}; an error where `split` is given")
    return splits


def _shard(data_root: Path, out: Path, cfg: ShardConfig, source: dict, index: FrameIndex, fields: list[str],
           splits: dict[str, list[int]], executor: ExecutorConfig, report: Progress) -> dict:
    config = cfg.record(fields)
    store = ShardStore(out, "pairs")
    _claim(out, config, sha256_file(data_root / MANIFEST))
    with open_executor(executor, out, inputs=[data_root / MANIFEST]) as run:
        check_frame_shards(data_root, source, run, report)
        ordered = load_or_make_plan(data_root, out, index, cfg, splits, run, report)
        store.remove_stale_temps(*splits)
        shards = write_shards(data_root, out, ordered, index, fields, run, report)

    entries, index_entry = store.write_index(shards, INDEX_NAMES["pairs"])
    split_col = ordered.column("split").to_numpy(zero_copy_only=False)
    counts = {"pairs": ordered.num_rows, **{name: int((split_col == name).sum()) for name in splits}}
    counts.update(plan_counts(out))
    manifest = {
        "kind": "pairs", "schema_version": SCHEMA_VERSION,
        "source": {"manifest_sha256": sha256_file(data_root / MANIFEST), "path": str(data_root)},
        "config": config, "splits": splits, "counts": counts, "index": index_entry, "shards": entries,
    }
    schemas.validate(manifest, "manifest", where=str(out / MANIFEST))
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


def _fields(cfg: ShardConfig, index: FrameIndex, data_root: Path) -> list[str]:
    """The fields to copy, in sample order: those asked for, every one the frames all have by
    default; ConfigError for one the frames lack."""
    if cfg.min_covisibility is not None and not index.holds(DEPTH.name):
        raise ConfigError("min_covisibility", f"needs depth, and {data_root} has no depth maps")
    if cfg.fields is None:
        return list(index.held)
    for f in cfg.fields:
        if not index.holds(f):
            raise ConfigError("fields", f"{f}: {data_root} has no {f} maps")
    return [f for f in FIELDS if f in cfg.fields]


def _claim(out: Path, config: dict, source_sha: str) -> None:
    """Tie ``out`` to this config and source (see run/claim.py); refuse one made otherwise. A
    claim with no plan yet (a run that failed early) is replaced, and its co-visibility caches
    with it."""
    def mismatch(have: dict) -> str:
        what = "another frame dataset" if have.get("source_manifest_sha256") != source_sha else "other arguments"
        return f"holds pairs made from {what}; use another `out` or the same arguments"

    def foreign() -> str | None:
        return "holds a dataset this command did not make; use another `out`" if (out / MANIFEST).exists() else None

    claim_output(out, out / "parts" / "config.json", {"config": config, "source_manifest_sha256": source_sha},
                 started=lambda: (out / "parts" / "plan.parquet").exists() or (out / MANIFEST).exists(),
                 foreign=foreign, mismatch=mismatch,
                 release=lambda: shutil.rmtree(out / "parts" / "covisibility", ignore_errors=True))

"""Planning pairs from index rows alone (no image is read): candidates drawn per window, the
angle filter, co-visibility measured (measure.py) and filtered, then the final order: scenes
split, the pairs of each split permuted and cut into shards. The plan is saved, so a resumed
run writes the same shards."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.geometry.pairs import baselines, draw_pairs, optical_axis_angles
from nrc_data.run.errors import ConfigError
from nrc_data.run.executor import Executor
from nrc_data.run.fileio import atomic_path

from .config import ShardConfig
from .index import FrameIndex
from .measure import measure


def plan_candidates(index: FrameIndex, cfg: ShardConfig) -> dict[str, np.ndarray]:
    """Candidate pairs as arrays: src, tgt (frame rows), scene, video, angle_deg, baseline_m.

    Video (scene, video) draws with its own generator, so its pairs never depend on others."""
    check_window(index, cfg)
    videos = index.videos()
    chunks = []
    for scene, video, first, n in videos:
        pairs = draw_pairs(n, cfg.window, cfg.stride, cfg.pairs_per_window, np.random.default_rng([cfg.seed, scene, video]))
        chunks.append(first + pairs)
    rows = np.concatenate(chunks) if chunks else np.zeros((0, 2), np.int64)
    src, tgt = rows[:, 0], rows[:, 1]
    return {
        "src": src, "tgt": tgt, "scene": index.scene[src], "video": index.video[src],
        # Rounded below the poses' float32 precision, so 30-degree turns measure exactly 30.
        "angle_deg": np.round(optical_axis_angles(index.cam2world[src], index.cam2world[tgt]), 4),
        "baseline_m": np.round(baselines(index.cam2world[src], index.cam2world[tgt]), 5),
    }


def check_window(index: FrameIndex, cfg: ShardConfig) -> None:
    """ValueError unless some video is at least a window long."""
    longest = max((n for *_, n in index.videos()), default=0)
    if longest < cfg.window:
        raise ConfigError("window", f"{cfg.window} is longer than every video (the longest has {longest} frames)")


def select(plan: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in plan.items()}


def order_pairs(plan: dict, splits: dict[str, list[int]], cfg: ShardConfig) -> pa.Table:
    """The final plan: pairs permuted with the seed, split by scene, numbered, cut into shards."""
    scene_split = np.full(max(max(v, default=0) for v in splits.values()) + 1, -1)
    for k, scenes in enumerate(splits.values()):
        scene_split[scenes] = k
    perm = np.random.default_rng([cfg.seed, 0x9A15]).permutation(len(plan["src"]))
    split_index = scene_split[plan["scene"]]
    columns: dict[str, list] = {k: [] for k in ("pair_id", "split", "shard", *plan)}
    next_id = 0
    for k, name in enumerate(splits):
        members = perm[split_index[perm] == k]
        for col, values in plan.items():
            columns[col].append(values[members])
        columns["pair_id"].append(np.arange(next_id, next_id + len(members)))
        columns["split"].append(np.full(len(members), name, dtype=object))
        shard_names = np.array([f"{name}/pairs-{i:06d}.tar" for i in range(-(-len(members) // cfg.pairs_per_shard))], dtype=object)
        columns["shard"].append(shard_names[np.arange(len(members)) // cfg.pairs_per_shard])
        next_id += len(members)
    # NaN co-visibility (frames without depth) becomes null.
    return pa.table({k: pa.array(np.concatenate(v), from_pandas=True) for k, v in columns.items()})


def load_or_make_plan(data_root, out, index, cfg, splits, run: Executor, report) -> pa.Table:
    path = out / "parts" / "plan.parquet"
    if path.is_file():
        return pq.read_table(path)
    plan = plan_candidates(index, cfg)
    counts = {"candidates": len(plan["src"])}
    if cfg.max_angle is not None:
        plan = select(plan, plan["angle_deg"] <= cfg.max_angle)
    counts["after_angle_filter"] = len(plan["src"])
    if index.has_depth:
        plan["covisibility"] = measure(data_root, out, index, plan, run, report)
        if cfg.min_covisibility is not None:
            plan = select(plan, plan["covisibility"] >= cfg.min_covisibility)
    else:
        plan["covisibility"] = np.full(len(plan["src"]), np.nan)
    counts["after_covisibility_filter"] = len(plan["src"])
    if len(plan["src"]) == 0:
        raise ValueError(f"the filters leave no pairs ({_describe(counts)}); loosen `max_angle` or `min_covisibility`")
    table = order_pairs(plan, splits, cfg)
    table = table.replace_schema_metadata({"nrc_counts": json.dumps(counts)})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return pq.read_table(path)


def plan_counts(out: Path) -> dict:
    meta = pq.read_schema(out / "parts" / "plan.parquet").metadata
    return json.loads(meta[b"nrc_counts"])


def _describe(counts: dict) -> str:
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in counts.items())

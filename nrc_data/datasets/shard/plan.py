"""Planning pairs from index rows alone (no image is read): every frame_step-th frame of each
video kept, candidates drawn per window or each frame's nearest views, the angle and baseline
filters, co-visibility measured (measure.py) and filtered (then, nearest, each target's first
sources), then the final order: scenes split, the pairs of each split permuted and cut into
shards. The plan is saved, so a resumed run writes the same shards."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.contract.fields import DEPTH
from nrc_data.geometry.pairs import draw_pairs, nearest_pairs, pair_angles, pair_baselines, rank_within
from nrc_data.run.errors import ConfigError
from nrc_data.run.executor import Executor
from nrc_data.run.fileio import atomic_path, parse_json

from .config import ShardConfig
from .index import FrameIndex
from .measure import measure


def plan_candidates(index: FrameIndex, cfg: ShardConfig) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Candidate pairs as arrays (src, tgt: frame rows; scene, video: the target's; angle_deg,
    baseline_m) that pass the filters needing poses alone (angle, baseline), and the counts
    ({"candidates", "after_angle_filter"[, "after_baseline_filter"][, "shortlisted"]}).

    window: pairs drawn per window of each video, each video with its own generator, so its
    pairs never depend on others'. nearest: each frame's NEAREST_SHORTLIST x pairs_per_frame
    nearest views when co-visibility is to filter them (the co-visibility filter then keeps
    the first pairs_per_frame that pass), pairs_per_frame otherwise."""
    check_window(index, cfg)
    if cfg.pairing == "window":
        rows, counts = _window_pairs(index, cfg), {}
    else:
        rows, counts = _nearest_pairs(index, cfg)
    src, tgt = rows[:, 0], rows[:, 1]
    plan = {"src": src, "tgt": tgt, "scene": index.scene[tgt], "video": index.video[tgt],
            "angle_deg": pair_angles(index.cam2world[src], index.cam2world[tgt]),
            "baseline_m": pair_baselines(index.cam2world[src], index.cam2world[tgt])}
    angle_ok = np.ones(len(src), bool) if cfg.max_angle is None else plan["angle_deg"] <= cfg.max_angle
    baseline_ok = np.ones(len(src), bool) if cfg.min_baseline is None else plan["baseline_m"] >= cfg.min_baseline
    if cfg.pairing == "nearest":
        # Ranked from a matrix product's angles: the recorded values have the last word, so that
        # a pair a float's last bit beyond a filter is dropped, never recorded beyond it.
        plan = select(plan, angle_ok & baseline_ok)
        return plan, {**counts, "shortlisted": len(plan["src"])}
    counts["candidates"] = len(src)
    plan, baseline_ok = select(plan, angle_ok), baseline_ok[angle_ok]
    counts["after_angle_filter"] = len(plan["src"])
    if cfg.min_baseline is not None:
        plan = select(plan, baseline_ok)
        counts["after_baseline_filter"] = len(plan["src"])
    return plan, counts


NEAREST_SHORTLIST = 4  # nearest views per wanted source measured when co-visibility filters them


def _window_pairs(index: FrameIndex, cfg: ShardConfig) -> np.ndarray:
    """(P, 2) (source, target) frame rows drawn per window of each video's kept frames."""
    chunks = [np.zeros((0, 2), np.int64)]
    for scene, video, rows in _kept_frames(index, cfg.frame_step):
        rng = np.random.default_rng([cfg.seed, scene, video])
        chunks.append(rows[draw_pairs(len(rows), cfg.window, cfg.stride, cfg.pairs_per_window, rng)])
    return np.concatenate(chunks)


def _nearest_pairs(index: FrameIndex, cfg: ShardConfig) -> tuple[np.ndarray, dict[str, int]]:
    """(P, 2) (source, target) frame rows: each scene's kept frames paired with their nearest
    views (geometry.pairs.nearest_pairs), by scene, target and rank; and the counts of every
    ordered pair of a scene's views, of those within the angle and of those also beyond the
    baseline (when it filters)."""
    measured = cfg.min_covisibility is not None and index.holds(DEPTH.name)
    k = cfg.pairs_per_frame * (NEAREST_SHORTLIST if measured else 1)
    by_scene: dict[int, list[np.ndarray]] = {}
    for scene, _, rows in _kept_frames(index, cfg.frame_step):
        by_scene.setdefault(scene, []).append(rows)
    chunks, counts = [np.zeros((0, 2), np.int64)], Counter()
    for scene, parts in by_scene.items():
        rows = np.concatenate(parts)
        pairs, scene_counts = nearest_pairs(index.cam2world[rows], k, cfg.max_angle, cfg.min_baseline)
        chunks.append(rows[pairs])
        counts.update(scene_counts)
    names = ["candidates", "after_angle_filter"] + (["after_baseline_filter"] if cfg.min_baseline is not None else [])
    return np.concatenate(chunks), {name: counts[name] for name in names}


def _kept_frames(index: FrameIndex, frame_step: int):
    """(scene, video, frame rows) per video: every ``frame_step``-th frame, from the first."""
    for scene, video, first, n in index.videos():
        yield scene, video, np.arange(first, first + n, frame_step)


def check_window(index: FrameIndex, cfg: ShardConfig) -> None:
    """ConfigError unless some video keeps at least a window of frames (window pairing)."""
    if cfg.pairing != "window":
        return
    longest = max((-(-n // cfg.frame_step) for *_, n in index.videos()), default=0)
    if longest < cfg.window:
        kept = f" at `frame_step` {cfg.frame_step}" if cfg.frame_step > 1 else ""
        raise ConfigError("window", f"{cfg.window} is longer than every video (the longest has {longest} frames{kept})")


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
    plan, counts = plan_candidates(index, cfg)
    if counts["candidates"] == 0:  # no filter to loosen: nothing to pair
        kept = f" at `frame_step` {cfg.frame_step}" if cfg.frame_step > 1 else ""
        raise ValueError(f"no pairs to draw: no scene has two views{kept}")
    if index.holds(DEPTH.name):
        plan["covisibility"] = measure(data_root, out, index, plan, run, report)
        if cfg.min_covisibility is not None:
            plan = select(plan, plan["covisibility"] >= cfg.min_covisibility)
    else:
        plan["covisibility"] = np.full(len(plan["src"]), np.nan)
    counts["after_covisibility_filter"] = len(plan["src"])
    if cfg.pairing == "nearest":  # each target's first sources in rank order, of those kept
        plan = select(plan, rank_within(plan["tgt"]) < cfg.pairs_per_frame)
        counts["nearest"] = len(plan["src"])
    if len(plan["src"]) == 0:
        names = [f"`{name}`" for name in ("max_angle", "min_baseline", "min_covisibility")
                 if getattr(cfg, name) is not None]  # only the filters that were set
        loosen = " or ".join(filter(None, [", ".join(names[:-1]), names[-1]]))
        raise ValueError(f"the filters leave no pairs ({_describe(counts)}); loosen {loosen}")
    table = order_pairs(plan, splits, cfg)
    table = table.replace_schema_metadata({"nrc_counts": json.dumps(counts)})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return pq.read_table(path)


def plan_counts(out: Path) -> dict:
    path = out / "parts" / "plan.parquet"
    return parse_json(pq.read_schema(path).metadata[b"nrc_counts"], f"{path}: its nrc_counts metadata is not JSON")


def _describe(counts: dict) -> str:
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in counts.items())

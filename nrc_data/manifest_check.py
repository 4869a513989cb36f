"""What a manifest says about its data, derived from the Parquet index and checked against it.

A manifest's counts, scene ranges and settings are written once, from the data; a reader must
not take them on trust (an edited or stale figure would verify, and ``stats`` would print it).
Everything here works on index columns as arrays: seconds at the paper's 1.5M frames.
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa

from .frames import scene_ranges

PLAN_COUNTS = ("candidates", "after_angle_filter", "after_covisibility_filter")  # pair counts that are not splits


def _ints(table: pa.Table, column: str) -> np.ndarray:
    return table.column(column).to_numpy().astype(np.int64)


def frame_figures(table: pa.Table) -> dict:
    """{"counts": {scenes, videos, frames}, "scene_ranges"} of a frame index."""
    scene, video = _ints(table, "scene"), _ints(table, "video")
    scenes = np.unique(scene)
    return {"counts": {"scenes": len(scenes), "videos": len(np.unique(scene * 100 + video)), "frames": table.num_rows},
            "scene_ranges": scene_ranges(scenes.tolist())}


def pair_figures(table: pa.Table, splits: dict) -> dict:
    """{"pairs": rows, <split>: rows of that split, ...} of a pair index."""
    split = table.column("split").to_numpy(zero_copy_only=False)
    return {"pairs": table.num_rows, **{name: int((split == name).sum()) for name in splits}}


def manifest_problems(manifest: dict, table: pa.Table, where: str) -> list[str]:
    """One line per figure of ``manifest`` (its file is ``where``) that its index contradicts."""
    if manifest["kind"] == "frames":
        return _frame_problems(manifest, table, where)
    return _pair_problems(manifest, table, where)


def _frame_problems(manifest: dict, table: pa.Table, where: str) -> list[str]:
    figures = frame_figures(table)
    problems = [f"{where}: counts.{name} is {manifest['counts'][name]} but the index holds {value}"
                for name, value in figures["counts"].items()
                if name != "frames" and manifest["counts"][name] != value]  # frames: against the shards, by verify
    if manifest["scene_ranges"] != figures["scene_ranges"]:
        problems.append(f"{where}: scene_ranges is {manifest['scene_ranges']} but the index holds scenes "
                        f"{figures['scene_ranges']}")
    if table.num_rows:
        problems += _generator_problems(manifest["generator"], table, where)
    return problems


def _generator_problems(generator: dict, table: pa.Table, where: str) -> list[str]:
    """The settings a backend records (procedural, ai2thor) that the index shows."""
    scene, video = _ints(table, "scene"), _ints(table, "video")
    problems = []
    videos, first, frames = np.unique(scene * 100 + video, return_index=True, return_counts=True)
    actions = generator.get("actions")
    if isinstance(actions, int) and (frames != actions).any():
        i = first[np.argmax(frames != actions)]
        problems.append(f"{where}: generator.actions is {actions} but video {video[i]} of scene {scene[i]} holds "
                        f"{frames[np.argmax(frames != actions)]} frames")
    per_scene = generator.get("videos_per_scene")
    scenes, counts = np.unique(videos // 100, return_counts=True)
    if isinstance(per_scene, int) and (counts != per_scene).any():
        k = np.argmax(counts != per_scene)
        problems.append(f"{where}: generator.videos_per_scene is {per_scene} but scene {scenes[k]} holds {counts[k]} videos")
    resolution = generator.get("resolution")
    width, height = _ints(table, "width"), _ints(table, "height")
    if isinstance(resolution, int) and ((width != resolution) | (height != resolution)).any():
        i = np.argmax((width != resolution) | (height != resolution))
        problems.append(f"{where}: generator.resolution is {resolution} but frame {table.column('key')[int(i)].as_py()} is "
                        f"{width[i]}x{height[i]}")
    total = generator.get("scenes")
    total = len(total) if isinstance(total, list) else total  # ai2thor lists scene names
    if isinstance(total, int) and scene.max() >= total:
        problems.append(f"{where}: generator.scenes is {generator['scenes']!r} but the index holds scene {scene.max()}")
    fov = generator.get("fov")
    if isinstance(fov, (int, float)) and 0 < fov < 180:
        fy = table.column("fy").to_numpy()
        expected = height / 2.0 / math.tan(math.radians(fov) / 2.0)
        if not np.allclose(fy, expected, rtol=1e-6):
            i = np.argmax(~np.isclose(fy, expected, rtol=1e-6))
            problems.append(f"{where}: generator.fov is {fov} but frame {table.column('key')[int(i)].as_py()} has fy {fy[i]:.6g} "
                            f"(a {fov} degree field of view gives {expected[i]:.6g})")
    return problems


def _pair_problems(manifest: dict, table: pa.Table, where: str) -> list[str]:
    counts, splits, config = manifest["counts"], manifest["splits"], manifest["config"]
    figures = pair_figures(table, splits)
    problems = [f"{where}: counts.{name} is {counts.get(name)} but the index holds {figures[name]} {name} pairs"
                for name in splits if counts.get(name) != figures[name]]
    problems += [f"{where}: counts.{name} is not a split of splits {sorted(splits)}"
                 for name in counts if name not in splits and name not in ("pairs", *PLAN_COUNTS)]
    if "after_covisibility_filter" in counts and counts["after_covisibility_filter"] != table.num_rows:
        problems.append(f"{where}: counts.after_covisibility_filter is {counts['after_covisibility_filter']} but the "
                        f"index holds {table.num_rows} pairs (what the last filter kept)")
    plan = [counts[name] for name in PLAN_COUNTS if name in counts]
    if plan != sorted(plan, reverse=True):
        problems.append(f"{where}: counts.{', counts.'.join(PLAN_COUNTS)} must not grow from one filter to the next, "
                        f"got {plan}")
    problems += _split_problems(splits, table, where)
    if table.num_rows:
        problems += _config_problems(config, table, where)
    return problems


def _split_problems(splits: dict, table: pa.Table, where: str) -> list[str]:
    problems = []
    owner: dict[int, str] = {}
    for name, scenes in splits.items():
        for s in scenes:
            if s in owner:
                problems.append(f"{where}: splits.{name} shares scene {s} with splits.{owner[s]}")
                return problems
            owner[s] = name
    split = table.column("split").to_numpy(zero_copy_only=False)
    scene = _ints(table, "scene")
    for name in np.unique(split).tolist():
        if name not in splits:
            problems.append(f"{where}: the index holds pairs of split {name!r}, which splits does not list")
            continue
        stray = np.setdiff1d(np.unique(scene[split == name]), np.array(splits[name], np.int64))
        if len(stray):
            problems.append(f"{where}: splits.{name} lacks scene {stray[0]}, which its pairs come from")
    return problems


def _config_problems(config: dict, table: pa.Table, where: str) -> list[str]:
    """The sharder's settings that every pair must meet."""
    problems = []
    key = table.column("key")
    gap = np.abs(_ints(table, "src_t") - _ints(table, "tgt_t"))
    if gap.max() >= config["window"]:
        problems.append(f"{where}: config.window is {config['window']} but pair {key[int(np.argmax(gap))].as_py()} is "
                        f"{gap.max()} frames apart")
    angle = table.column("angle_deg").to_numpy()
    if config["max_angle"] is not None and angle.max() > config["max_angle"]:
        problems.append(f"{where}: config.max_angle is {config['max_angle']} but pair {key[int(np.argmax(angle))].as_py()} "
                        f"has angle_deg {angle.max()}")
    covis = table.column("covisibility").fill_null(-1.0).to_numpy()
    if config["min_covisibility"] is not None and covis.min() < config["min_covisibility"]:
        problems.append(f"{where}: config.min_covisibility is {config['min_covisibility']} but pair "
                        f"{key[int(np.argmin(covis))].as_py()} has covisibility {covis.min() if covis.min() >= 0 else None}")
    for field in ("depth", "inst"):
        held = table.column(f"src_{field}_offset").null_count == 0
        if held != (field in config["fields"]):
            problems.append(f"{where}: config.fields is {config['fields']} but the shards "
                            f"{'hold' if held else 'lack'} {field} maps")
    return problems

"""What a manifest says about its data, derived from the Parquet index and checked against it.

A manifest's counts, scene ranges and settings are written once, from the data; a reader must
not take them on trust (an edited or stale figure would verify, and ``stats`` would print it).
``IndexFigures`` gathers what the index shows one table at a time (verify feeds it one row
group, one shard's part, at a time: memory does not grow with the index), working on columns
as arrays: seconds at the paper's 1.5M frames.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pyarrow as pa

from .fields import FIELDS, MAPS, SIDES
from .manifest import pair_setting, scene_ranges

# Pair counts that are not splits, in the plan's order; the last one a manifest has is what the index holds.
PLAN_COUNTS = ("candidates", "after_angle_filter", "after_baseline_filter", "shortlisted", "after_covisibility_filter",
               "nearest")


def _ints(table: pa.Table, column: str) -> np.ndarray:
    return table.column(column).to_numpy().astype(np.int64)


class IndexFigures:
    """The figures of ``manifest``'s index, gathered from its rows with ``add(table)``."""

    def __init__(self, manifest: dict):
        self.manifest, self.kind, self.rows = manifest, manifest["kind"], 0
        self.videos: Counter = Counter()  # frames: (scene, video) -> frames
        self.split_pairs: Counter = Counter()  # pairs: split -> pairs
        self.split_scenes: dict[str, set[int]] = {}  # pairs: split -> the scenes its pairs come from
        self.extreme: dict[str, tuple[float, str]] = {}  # pairs: check -> (its worst value, that pair's key)
        self.maps: dict[str, set[bool]] = {f: set() for f in MAPS}  # pairs: does a row hold the field?
        self.contradictions: dict[str, str] = {}  # frames: setting -> the first row contradicting it; pairs too
        self.targets: Counter = Counter()  # pairs of a nearest pairing: target key -> its pairs
        self.complete = False  # set by the reader once every row of the index was added

    def add(self, table: pa.Table) -> "IndexFigures":
        self.rows += table.num_rows
        if table.num_rows:
            (self._add_frames if self.kind == "frames" else self._add_pairs)(table)
        return self

    def figures(self) -> dict:
        """frames: {"counts": {scenes, videos, frames}, "scene_ranges"}; pairs: {"pairs": rows,
        <split>: rows of that split, ...} for the manifest's splits."""
        if self.kind == "pairs":
            return {"pairs": self.rows, **{name: self.split_pairs[name] for name in self.manifest["splits"]}}
        scenes = sorted({s for s, _ in self.videos})
        return {"counts": {"scenes": len(scenes), "videos": len(self.videos), "frames": self.rows},
                "scene_ranges": scene_ranges(scenes)}

    # --- gathering ---------------------------------------------------------------------------

    def _add_frames(self, table: pa.Table) -> None:
        scene, video = _ints(table, "scene"), _ints(table, "video")
        ids, counts = np.unique(scene * 100 + video, return_counts=True)
        self.videos.update({(int(i // 100), int(i % 100)): int(n) for i, n in zip(ids, counts)})
        generator = self.manifest["generator"]
        width, height = _ints(table, "width"), _ints(table, "height")
        resolution = generator.get("resolution")
        if isinstance(resolution, int):
            self._contradiction("resolution", table, (width != resolution) | (height != resolution),
                                lambda i: f"frame {{key}} is {width[i]}x{height[i]}")
        fov = generator.get("fov")
        if isinstance(fov, (int, float)) and 0 < fov < 180:
            fy = table.column("fy").to_numpy()
            expected = height / 2.0 / math.tan(math.radians(fov) / 2.0)
            self._contradiction("fov", table, ~np.isclose(fy, expected, rtol=1e-6),
                                lambda i: f"frame {{key}} has fy {fy[i]:.6g} (a {fov} degree field of view "
                                          f"gives {expected[i]:.6g})")

    def _contradiction(self, setting: str, table: pa.Table, bad: np.ndarray, describe) -> None:
        if setting not in self.contradictions and bad.any():
            i = int(np.argmax(bad))
            self.contradictions[setting] = describe(i).format(key=table.column("key")[i].as_py())

    def _add_pairs(self, table: pa.Table) -> None:
        split, scene = table.column("split").to_numpy(zero_copy_only=False), _ints(table, "scene")
        for name in np.unique(split).tolist():
            self.split_pairs[name] += int((split == name).sum())
            self.split_scenes.setdefault(name, set()).update(np.unique(scene[split == name]).tolist())
        key = table.column("key")
        self._extreme("gap", np.abs(_ints(table, "src_t") - _ints(table, "tgt_t")), key, max)
        self._extreme("angle", table.column("angle_deg").to_numpy(), key, max)
        self._extreme("baseline", table.column("baseline_m").to_numpy(), key, min)
        self._extreme("covisibility", table.column("covisibility").fill_null(-1.0).to_numpy(), key, min)
        config = self.manifest.get("config", {})
        step = pair_setting(config, "frame_step")  # the kept frames are every step-th of a video, from t = 0
        src_t, tgt_t = _ints(table, "src_t"), _ints(table, "tgt_t")
        self._contradiction("frame_step", table, (src_t % step != 0) | (tgt_t % step != 0),
                            lambda i: f"pair {{key}} joins frames t = {src_t[i]} and {tgt_t[i]}")
        if pair_setting(config, "pairing") == "nearest":
            self.targets.update(table.column("tgt_key").to_pylist())
        for field in MAPS:
            column = f"{FIELDS[field].in_pair(SIDES[0])}_offset"  # absent: an opt-in field no pair holds
            nulls = table.column(column).null_count if column in table.column_names else table.num_rows
            if nulls < table.num_rows:
                self.maps[field].add(True)  # a pair holds the field
            if nulls:
                self.maps[field].add(False)  # a pair lacks it

    def _extreme(self, check: str, values: np.ndarray, key, pick) -> None:
        i = int(np.argmax(values) if pick is max else np.argmin(values))
        seen = self.extreme.get(check)
        if seen is None or pick(values[i], seen[0]) != seen[0]:
            self.extreme[check] = (values[i].item(), key[i].as_py())


def manifest_problems(manifest: dict, figures: IndexFigures, where: str) -> list[str]:
    """One line per figure of ``manifest`` (its file is ``where``) that its index contradicts."""
    if manifest["kind"] == "frames":
        return _frame_problems(manifest, figures, where)
    return _pair_problems(manifest, figures, where)


def _frame_problems(manifest: dict, figures: IndexFigures, where: str) -> list[str]:
    shown = figures.figures()
    problems = [f"{where}: counts.{name} is {manifest['counts'][name]} but the index holds {value}"
                for name, value in shown["counts"].items()
                if name != "frames" and manifest["counts"][name] != value]  # frames: against the shards, by verify
    if manifest["scene_ranges"] != shown["scene_ranges"]:
        problems.append(f"{where}: scene_ranges is {manifest['scene_ranges']} but the index holds scenes "
                        f"{shown['scene_ranges']}")
    if figures.rows:
        problems += _generator_problems(manifest["generator"], figures, where)
    if "sources" in manifest:
        problems += _source_problems(manifest["sources"], figures, where)
    return problems


def _source_problems(sources: dict, figures: IndexFigures, where: str) -> list[str]:
    """An import's sources: one per scene of the index, as many videos as it holds, names unique."""
    videos = Counter(scene for scene, _ in figures.videos)
    listed = {int(s) for s in sources}
    problems = [f"{where}: sources lists scene {s}, which the index does not hold" for s in sorted(listed - set(videos))]
    problems += [f"{where}: sources lacks scene {s} of the index" for s in sorted(set(videos) - listed)]
    problems += [f"{where}: sources.{s}.videos names {len(sources[str(s)]['videos'])} videos but scene {s} holds "
                 f"{videos[s]}" for s in sorted(listed & set(videos)) if len(sources[str(s)]["videos"]) != videos[s]]
    names = Counter(source["name"] for source in sources.values())
    problems += [f"{where}: sources name {name!r} for {n} scenes (a split is keyed by it)"
                 for name, n in sorted(names.items()) if n > 1]
    return problems


def _generator_problems(generator: dict, figures: IndexFigures, where: str) -> list[str]:
    """The settings a backend records (procedural, ai2thor) that the index shows."""
    problems = []
    actions = generator.get("actions")
    wrong = [(sv, n) for sv, n in sorted(figures.videos.items()) if n != actions]
    if isinstance(actions, int) and wrong:
        (scene, video), n = wrong[0]
        problems.append(f"{where}: generator.actions is {actions} but video {video} of scene {scene} holds {n} frames")
    per_scene = generator.get("videos_per_scene")
    videos = Counter(scene for scene, _ in figures.videos)
    wrong = [(scene, n) for scene, n in sorted(videos.items()) if n != per_scene]
    if isinstance(per_scene, int) and wrong:
        problems.append(f"{where}: generator.videos_per_scene is {per_scene} but scene {wrong[0][0]} holds "
                        f"{wrong[0][1]} videos")
    for setting in ("resolution", "fov"):
        if setting in figures.contradictions:
            problems.append(f"{where}: generator.{setting} is {generator[setting]} but {figures.contradictions[setting]}")
    total = generator.get("scenes")
    total = len(total) if isinstance(total, list) else total  # ai2thor lists scene names
    last = max(scene for scene, _ in figures.videos)
    if isinstance(total, int) and last >= total:
        problems.append(f"{where}: generator.scenes is {generator['scenes']!r} but the index holds scene {last}")
    return problems


def _pair_problems(manifest: dict, figures: IndexFigures, where: str) -> list[str]:
    counts, splits, config = manifest["counts"], manifest["splits"], manifest["config"]
    shown = figures.figures()
    problems = [f"{where}: counts.{name} is {counts.get(name)} but the index holds {shown[name]} {name} pairs"
                for name in splits if counts.get(name) != shown[name]]
    problems += [f"{where}: counts.{name} is not a split of splits {sorted(splits)}"
                 for name in counts if name not in splits and name not in ("pairs", *PLAN_COUNTS)]
    steps = [name for name in PLAN_COUNTS if name in counts]
    last = steps[-1] if steps and steps[-1] in ("after_covisibility_filter", "nearest") else None
    if last and counts[last] != figures.rows:
        problems.append(f"{where}: counts.{last} is {counts[last]} but the "
                        f"index holds {figures.rows} pairs (what the last filter kept)")
    plan = [counts[name] for name in steps]
    if plan != sorted(plan, reverse=True):
        problems.append(f"{where}: counts.{', counts.'.join(steps)} must not grow from one filter to the next, "
                        f"got {plan}")
    problems += _split_problems(splits, figures, where)
    if figures.rows:
        problems += _config_problems(config, figures, where)
    return problems


def _split_problems(splits: dict, figures: IndexFigures, where: str) -> list[str]:
    problems = []
    owner: dict[int, str] = {}
    for name, scenes in splits.items():
        for s in scenes:
            if s in owner:
                problems.append(f"{where}: splits.{name} shares scene {s} with splits.{owner[s]}")
                return problems
            owner[s] = name
    for name, scenes in sorted(figures.split_scenes.items()):
        if name not in splits:
            problems.append(f"{where}: the index holds pairs of split {name!r}, which splits does not list")
            continue
        stray = sorted(scenes - set(splits[name]))
        if stray:
            problems.append(f"{where}: splits.{name} lacks scene {stray[0]}, which its pairs come from")
    return problems


def _config_problems(config: dict, figures: IndexFigures, where: str) -> list[str]:
    """The sharder's settings that every pair must meet."""
    problems = []
    (gap, gap_key), (angle, angle_key), (covis, covis_key), (baseline, baseline_key) = (
        figures.extreme[c] for c in ("gap", "angle", "covisibility", "baseline"))
    step = pair_setting(config, "frame_step")
    if pair_setting(config, "pairing") == "window" and gap > (config["window"] - 1) * step:
        problems.append(f"{where}: config.window is {config['window']}{f' (frame_step {step})' if step > 1 else ''} "
                        f"but pair {gap_key} is {gap} frames apart")
    if config["max_angle"] is not None and angle > config["max_angle"]:
        problems.append(f"{where}: config.max_angle is {config['max_angle']} but pair {angle_key} has angle_deg {angle}")
    if pair_setting(config, "min_baseline") is not None and baseline < config["min_baseline"]:
        problems.append(f"{where}: config.min_baseline is {config['min_baseline']} but pair {baseline_key} has "
                        f"baseline_m {baseline}")
    if config["min_covisibility"] is not None and covis < config["min_covisibility"]:
        problems.append(f"{where}: config.min_covisibility is {config['min_covisibility']} but pair {covis_key} has "
                        f"covisibility {covis if covis >= 0 else None}")
    if "frame_step" in figures.contradictions:
        problems.append(f"{where}: config.frame_step is {step} but {figures.contradictions['frame_step']}")
    if figures.targets:
        target, most = figures.targets.most_common(1)[0]
        if most > config["pairs_per_frame"]:
            problems.append(f"{where}: config.pairs_per_frame is {config['pairs_per_frame']} but target {target} "
                            f"has {most} pairs")
    for field in MAPS:
        held = figures.maps[field] == {True}  # every pair holds it
        if held != (field in config["fields"]):
            problems.append(f"{where}: config.fields is {config['fields']} but the shards "
                            f"{'hold' if held else 'lack'} {field} maps")
    return problems

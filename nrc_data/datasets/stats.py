"""``nrc-data stats``: what a dataset holds, from its index and a sample of its frames.

Counts and scene ranges are derived from the index (checked against the manifest's sha256),
class names from the frames' records, never copied from the manifest, whose figures ``verify``
checks."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np

from nrc_data.contract.fields import DEPTH, INST
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.manifest_check import IndexFigures
from nrc_data.contract.reader import FrameReader
from nrc_data.run.errors import MAX_COUNT
from nrc_data.run.typed import check_range


def frame_stats(root: Path, sample: int = 64) -> dict:
    """Counts from the index; class coverage and depth from ``sample`` evenly spaced frames
    (0: counts only)."""
    check_range("sample", sample, 0, MAX_COUNT)
    root = Path(root)
    manifest = load_manifest(root, kind="frames")
    table = load_index(root, manifest)
    per_video = Counter(zip(table.column("scene").to_pylist(), table.column("video").to_pylist()))
    lengths = list(per_video.values()) or [0]
    stats = {
        **IndexFigures(manifest).add(table).figures(),
        "frames_per_video": {"min": min(lengths), "max": max(lengths)},
        "actions": dict(sorted(Counter(table.column("action").to_pylist()).items())),
        "bytes": sum((root / e["path"]).stat().st_size for e in manifest["shards"]),
    }
    n = table.num_rows
    if n == 0 or sample == 0:
        return stats
    picks = np.unique(np.linspace(0, n - 1, min(sample, n)).round().astype(int))
    pixels: Counter = Counter()
    depths, instances_per_frame, total = [], [], 0
    rows = table.take(picks).to_pylist()
    with FrameReader(root) as reader:
        for row in rows:
            frame = reader.frame(row, fields=(INST.name, DEPTH.name))
            if frame.inst is not None:
                ids, counts = np.unique(frame.inst, return_counts=True)
                for i, c in zip(ids.tolist(), counts.tolist()):
                    name = frame.record["instances"][str(i)]["class_name"] if i else "void"  # the frame's, not the manifest's
                    pixels[name] += c
                total += frame.inst.size
                instances_per_frame.append(len(frame.record["instances"]))
            if frame.depth is not None:
                depths.append(frame.depth[frame.depth > 0])
    if total:
        stats["class_pixels_pct"] = {k: round(100.0 * v / total, 2) for k, v in pixels.most_common()}
        stats["instances_per_frame_mean"] = round(float(np.mean(instances_per_frame)), 2)
    if depths:
        d = np.concatenate(depths)
        stats["depth_m"] = {"min": round(float(d.min()), 3), "mean": round(float(d.mean()), 3), "max": round(float(d.max()), 3)}
    stats["sampled_frames"] = len(rows)
    return stats


def format_stats(stats: dict) -> str:
    c = stats["counts"]
    lines = [
        f"scenes {c['scenes']}  videos {c['videos']}  frames {c['frames']}  ({stats['bytes'] / 1e6:.1f} MB)",
        f"scene ranges {stats['scene_ranges']}",
        f"frames per video {stats['frames_per_video']['min']}..{stats['frames_per_video']['max']}",
        "actions " + "  ".join(f"{k} {v}" for k, v in stats["actions"].items()),
    ]
    if "class_pixels_pct" in stats:
        lines.append(f"classes by pixel share, over {stats['sampled_frames']} sampled frames:")
        lines += [f"  {name:<14} {pct:6.2f}%" for name, pct in stats["class_pixels_pct"].items()]
        lines.append(f"instances per frame (mean) {stats['instances_per_frame_mean']}")
    if "depth_m" in stats:
        d = stats["depth_m"]
        lines.append(f"depth (m) min {d['min']}  mean {d['mean']}  max {d['max']}")
    return "\n".join(lines)


def pair_stats(root: Path) -> dict:
    """Counts per split and histograms of angle, baseline and co-visibility from pairs.parquet."""
    root = Path(root)
    manifest = load_manifest(root, kind="pairs")
    index = load_index(root, manifest)
    counts = IndexFigures(manifest).add(index).figures()
    table = index.select(["split", "scene", "angle_deg", "baseline_m", "covisibility"])
    split = table.column("split").to_numpy(zero_copy_only=False)
    covis = table.column("covisibility").to_numpy(zero_copy_only=False)
    covis = covis[np.array([c is not None and c == c for c in covis], bool)].astype(np.float64) if len(covis) else covis
    scene = table.column("scene").to_numpy()
    baselines = table.column("baseline_m").to_numpy()
    return {
        "counts": counts,
        "splits": {name: {"scenes": len(np.unique(scene[split == name])), "pairs": counts[name]}
                   for name in sorted(manifest["splits"], key=_split_order)},
        "config": manifest["config"],
        "histograms": {
            "angle_deg": _histogram(table.column("angle_deg").to_numpy(), np.arange(0, 190, 10)),
            "baseline_m": _histogram(baselines, baseline_edges(float(baselines.max(initial=0.0)))),
            "covisibility": _histogram(covis, np.linspace(0, 1, 11)),
        },
    }


def baseline_edges(largest: float, bins: int = 8) -> np.ndarray:
    """Bin edges for baselines up to ``largest``, in the dataset's units: 0.25 apart up to 2
    where the largest lies in [0.5, 2] (metres: a planner's step is 0.25 m), else ``bins``
    round steps (1, 2, 2.5 or 5 x 10^k) from 0 past it (an import's own units: millimetres, a
    unit sphere)."""
    if 0.5 <= largest <= 2 or largest <= 0:
        return np.arange(0, 2.01, 0.25)
    raw = largest / bins
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 2.5, 5, 10) if m * power >= raw * (1 - 1e-12))
    return np.arange(bins + 1) * step


def _histogram(values: np.ndarray, edges: np.ndarray) -> list[tuple[float, float, int]]:
    """Counts in right-closed bins (lo, hi], the first one [lo, hi], so that values on a
    threshold (a 30 degree turn, --max-angle 30) count in the bin that ends there."""
    if len(values) == 0:
        return []
    edges = np.append(edges[:-1], max(edges[-1], float(values.max())))
    bins = np.clip(np.searchsorted(edges, values, side="left") - 1, 0, len(edges) - 2)
    counts = np.bincount(bins, minlength=len(edges) - 1)
    last = int(np.flatnonzero(counts).max()) + 1
    return [(float(edges[i]), float(edges[i + 1]), int(counts[i])) for i in range(last)]


def format_pair_stats(stats: dict) -> str:
    config = stats["config"]
    drawing = (f"nearest {config['pairs_per_frame']} per frame" if config.get("pairing") == "nearest"
               else f"window {config['window']}")
    added = "".join(f", {name.replace('_', ' ')} {config[name]}" for name in ("frame_step", "min_baseline") if name in config)
    lines = [f"pairs {stats['counts']['pairs']}  ({drawing}{added}, "
             f"max angle {config['max_angle']}, min co-visibility {config['min_covisibility']})"]
    lines += [f"  {name:<6} {s['pairs']:>9} pairs  {s['scenes']:>5} scenes" for name, s in stats["splits"].items()]
    for name, hist in stats["histograms"].items():
        if not hist:
            lines.append(f"{name}: no values")
            continue
        lines.append(f"{name}:")
        top = max(c for *_, c in hist) or 1
        lines += [f"  {lo:7.2f} .. {hi:7.2f} {count:>9}  {'#' * round(40 * count / top)}" for lo, hi, count in hist]
    return "\n".join(lines)


def _split_order(name: str) -> tuple[int, str]:
    return ({"train": 0, "val": 1, "test": 2}.get(name, 3), name)

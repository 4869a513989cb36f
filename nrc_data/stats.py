"""``nrc-data stats``: what a frame dataset holds, from its index and a sample of its frames."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from .frames import decode_png16, load_manifest, read_field


def frame_stats(root: Path, sample: int = 64) -> dict:
    """Counts from the index; class coverage and depth from ``sample`` evenly spaced frames."""
    root = Path(root)
    manifest = load_manifest(root, kind="frames")
    table = pq.read_table(root / manifest["index"]["path"])
    per_video = Counter(zip(table.column("scene").to_pylist(), table.column("video").to_pylist()))
    lengths = list(per_video.values()) or [0]
    stats = {
        "counts": manifest["counts"],
        "scene_ranges": manifest["scene_ranges"],
        "frames_per_video": {"min": min(lengths), "max": max(lengths)},
        "actions": dict(sorted(Counter(table.column("action").to_pylist()).items())),
        "bytes": sum(e["bytes"] for e in manifest["shards"]),
    }
    n = table.num_rows
    if n == 0 or sample <= 0:
        return stats
    classes = manifest["classes"]
    picks = np.unique(np.linspace(0, n - 1, min(sample, n)).round().astype(int))
    pixels: Counter = Counter()
    depths, instances_per_frame, total = [], [], 0
    rows = table.take(picks).to_pylist()
    for row in rows:
        record = json.loads(read_field(root, row, "json"))
        if row["inst_offset"] is not None:
            inst = decode_png16(read_field(root, row, "inst"))
            ids, counts = np.unique(inst, return_counts=True)
            for i, c in zip(ids.tolist(), counts.tolist()):
                name = classes[str(record["instances"][str(i)]["class_id"])] if i else "void"
                pixels[name] += c
            total += inst.size
            instances_per_frame.append(len(record["instances"]))
        if row["depth_offset"] is not None:
            d = decode_png16(read_field(root, row, "depth")).astype(np.float64) * record["depth_scale"]
            depths.append(d[d > 0])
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

"""Sharder scale and throughput: one JSON line.

plan_*: planning pairs (windows, pair drawing, angles, splits, permutation, shard assignment)
over a synthetic 1.5M-frame index (500 scenes x 10 videos x 300 frames, index rows only), in
a child process so that its peak RSS is its own.
write_ratio_vs_copy: writing pair shards from a real collected dataset (checking the frame
shards' sha256 first, as shard does, then writing), in bytes/s, over a plain copy of the same
frame bytes (read by offset in frame order) into a tar, same run; the copy is fsynced before
it ends, as each shard is (write_ratio_vs_unsynced_copy: against a copy left in the page
cache). check_share: the part of the writing time spent checking the frame shards.

    python benchmarks/shard.py [--scenes 500] [--videos 10] [--frames 300]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.contract import schemas
from nrc_data.contract.fields import frame_key
from nrc_data.contract.manifest import load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.tar import TarShardWriter
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.datasets.shard.command import check_frame_shards
from nrc_data.datasets.shard.index import FrameIndex
from nrc_data.datasets.shard.plan import order_pairs, plan_candidates
from nrc_data.datasets.shard.write import write_shards
from nrc_data.geometry.camera import pose_from_heading
from nrc_data.geometry.pairs import split_scenes
from nrc_data.run.fileio import sha256_file
from nrc_data.sources.collect import CollectConfig, collect


def synthetic_index(path: Path, scenes: int, videos: int, frames: int) -> int:
    """A frames.parquet of random-walk poses, written scene by scene."""
    rng = np.random.default_rng(0)
    with pq.ParquetWriter(path, schemas.index_schema("frames")) as writer:
        for s in range(scenes):
            n = videos * frames
            yaw = np.cumsum(rng.choice([-30.0, 0.0, 30.0], n)) % 360
            pos = np.cumsum(rng.normal(0, 0.1, (n, 3)), 0)
            poses = np.stack([pose_from_heading(p, y) for p, y in zip(pos, yaw)]).reshape(n, 16).astype(np.float32)
            video = np.repeat(np.arange(videos), frames)
            t = np.tile(np.arange(frames), videos)
            cols = {
                "key": [frame_key(s, int(v), int(i)) for v, i in zip(video, t)], "scene": np.full(n, s, np.int32),
                "video": video.astype(np.int16), "t": t.astype(np.int32), "action": ["MoveAhead"] * n,
                "width": np.full(n, 128, np.int32), "height": np.full(n, 128, np.int32),
                "fx": np.full(n, 64.0), "fy": np.full(n, 64.0), "cx": np.full(n, 64.0), "cy": np.full(n, 64.0),
                "cam2world": pa.FixedSizeListArray.from_arrays(pa.array(poses.ravel()), 16),
                "shard": [f"frames/frames-{s:06d}.tar"] * n, "rgb_name": ["rgb.jpg"] * n,
            }
            for f in ("rgb", "depth", "inst", "json"):
                cols[f"{f}_offset"] = np.arange(n, dtype=np.int64) * 4096
                cols[f"{f}_size"] = np.full(n, 1000, np.int64)
            writer.write_table(pa.table(cols, schema=schemas.index_schema("frames")))
    return scenes * videos * frames


def plan_child(index_path: str) -> None:
    """Run in a child: time planning over the index, print seconds and peak RSS."""
    start = time.perf_counter()
    root = Path(index_path).parent
    manifest = {"kind": "frames", "index": {"path": Path(index_path).name, "sha256": sha256_file(Path(index_path))}}
    index = FrameIndex.load(root, manifest)
    cfg = ShardConfig(window=5, max_angle=45.0)
    plan, _ = plan_candidates(index, cfg)  # the angle filter applied
    plan["covisibility"] = np.full(len(plan["src"]), np.nan)
    splits = split_scenes(sorted(set(index.scene.tolist())), dict(cfg.split), cfg.seed)
    table = order_pairs(plan, splits, cfg)
    seconds = time.perf_counter() - start
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"plan_s": seconds, "plan_peak_rss_mb": rss_mb, "pairs": table.num_rows}))


def write_ratio(tmp: Path) -> dict:
    data = tmp / "frames"
    collect(data, CollectConfig(scenes=3, videos_per_scene=2, actions=150, resolution=128))
    pairs = tmp / "pairs"
    cfg = ShardConfig(window=5, pairs_per_window=1, split=(("train", 1.0),))  # full shards, as at scale
    manifest = shard(data, pairs, cfg)
    # Time the writing alone: the same shards again, into a fresh directory each time.
    source = load_manifest(data)
    index = FrameIndex.load(data, source)
    ordered = pq.read_table(pairs / "parts" / "plan.parquet")

    def write_rate(run: int) -> tuple[float, float]:
        """(bytes/s, the share of the time spent checking the frame shards)."""
        target = tmp / f"again-{run}"
        start = time.perf_counter()
        check_frame_shards(data, source)
        checked = time.perf_counter()
        write_shards(data, target, ordered, index, manifest["config"]["fields"])
        seconds = time.perf_counter() - start
        written = sum(p.stat().st_size for p in target.glob("*/*.tar"))
        shutil.rmtree(target)
        return written / seconds, (checked - start) / seconds

    frames = {r["key"]: r for r in pq.read_table(data / "frames.parquet").to_pylist()}
    needed = sorted(k for r in pq.read_table(pairs / "pairs.parquet").to_pylist() for k in (r["src_key"], r["tgt_key"]))

    def plain_copy(path: Path, durable: bool) -> float:
        """Bytes/s copying the same frame fields, by offset in frame order, into one tar."""
        start = time.perf_counter()
        with FrameReader(data) as reader, open(path, "wb") as f:
            writer = TarShardWriter(f)
            for i, key in enumerate(needed):  # a frame's members in one write, as the sharder does
                writer.add_members([(f"c{i:09d}.{field}", reader.read(frames[key], field)) for field in ("rgb", "depth", "inst")])
            writer.close()
            if durable:  # as every shard the sharder writes is, before its rename
                f.flush()
                os.fsync(f.fileno())
        return writer.offset / (time.perf_counter() - start)

    # Best of 9 interleaved runs of each: single runs of ~50 ms vary +-20% on this machine.
    runs = [(*write_rate(r), plain_copy(tmp / "copy-synced.tar", True), plain_copy(tmp / "copy.tar", False)) for r in range(9)]
    rate, synced, unsynced = (max(r[k] for r in runs) for k in (0, 2, 3))
    check_share = min(r[1] for r in runs)
    return {"write_bytes_per_s": rate, "copy_bytes_per_s": synced, "copy_unsynced_bytes_per_s": unsynced,
            "check_share": check_share,
            "write_ratio_vs_copy": rate / synced, "write_ratio_vs_unsynced_copy": rate / unsynced,
            "pairs_written": manifest["counts"]["pairs"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=500)
    ap.add_argument("--videos", type=int, default=10)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        plan_child(args.child)
        return
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        n = synthetic_index(tmp / "frames.parquet", args.scenes, args.videos, args.frames)
        child = subprocess.run([sys.executable, __file__, "--child", str(tmp / "frames.parquet")],
                               capture_output=True, text=True, check=True)
        plan = json.loads(child.stdout.strip().splitlines()[-1])
        (tmp / "frames.parquet").unlink()
        ratio = write_ratio(tmp)
    print(json.dumps({
        "benchmark": "shard", "plan_frames": n, "plan_s": round(plan["plan_s"], 2),
        "plan_peak_rss_mb": round(plan["plan_peak_rss_mb"], 1), "plan_pairs": plan["pairs"],
        "write_ratio_vs_copy": round(ratio["write_ratio_vs_copy"], 3),
        "write_ratio_vs_unsynced_copy": round(ratio["write_ratio_vs_unsynced_copy"], 3),
        "check_share": round(ratio["check_share"], 3),
        "write_mb_per_s": round(ratio["write_bytes_per_s"] / 1e6, 1),
        "copy_mb_per_s": round(ratio["copy_bytes_per_s"] / 1e6, 1),
        "copy_unsynced_mb_per_s": round(ratio["copy_unsynced_bytes_per_s"] / 1e6, 1),
        "pairs_written": ratio["pairs_written"],
    }))


if __name__ == "__main__":
    main()

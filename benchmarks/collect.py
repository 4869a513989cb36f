"""Collector throughput at 128 px on one core: one JSON line.

frames_per_s_per_core: an end-to-end single-process `collect` (scene generation, planning,
rendering, encoding, writing the shard, the index and the manifest). The breakdown times the
same stages separately on the frames of one scene, and the naive baseline (every pixel's ray
against every box, vectorised in numpy) renders the same poses in the same run.

    python benchmarks/collect.py [--scenes 2] [--actions 150]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from nrc_data.contract.codecs import JPEG_QUALITY
from nrc_data.contract.records import Frame, encode_frame
from nrc_data.contract.tar import TarShardWriter
from nrc_data.geometry.camera import intrinsics_from_fov, pixel_directions, pose_from_heading
from nrc_data.sim.planner import FreeSpace, PlannerConfig, plan_video, start_states
from nrc_data.sim.render import RENDERED, BoxRenderer
from nrc_data.sim.scene import make_scene, scene_rng
from nrc_data.sources.collect import CollectConfig, collect


def naive_render_depth(scene, dirs_cam, pose):
    """Every ray against every box at once: (HW, N, 3) slab arrays."""
    d = dirs_cam @ pose[:3, :3].T
    inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    lo = (scene.lo - pose[:3, 3])[None]
    hi = (scene.hi - pose[:3, 3])[None]
    t1, t2 = lo * inv[:, None], hi * inv[:, None]
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    t = np.where((t_near <= t_far) & (t_far > 0), t_near, np.inf)
    return t.min(1), t.argmin(1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--actions", type=int, default=150)
    ap.add_argument("--resolution", type=int, default=128)
    args = ap.parse_args()
    res = args.resolution
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    with tempfile.TemporaryDirectory() as tmp:
        cfg = CollectConfig(scenes=args.scenes, videos_per_scene=1, actions=args.actions, resolution=res)
        start = time.perf_counter()
        cpu0 = time.process_time()
        collect(Path(tmp) / "d", cfg)
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu0
        frames = args.scenes * args.actions

    # Breakdown on scene 0's video: render, encode, write, and the naive renderer.
    scene = make_scene(0, 0)
    free = FreeSpace(scene, 0.2)
    K = intrinsics_from_fov(res, res, 90.0)
    renderer = BoxRenderer(scene, K, res, res)
    start_state = start_states(free, 1, 30.0, scene_rng(0, 0, 1))[0]
    states, _ = plan_video(free, start_state, args.actions, PlannerConfig(), scene_rng(0, 0, 2))
    poses = [pose_from_heading((s.x, 1.5, s.z), s.yaw, s.pitch) for s in states]
    t0 = time.perf_counter()
    renders = [renderer.render(p) for p in poses]
    t_render = (time.perf_counter() - t0) / len(poses)
    record = {"scene": 0, "video": 0, "t": 0}
    t0 = time.perf_counter()
    encoded = [encode_frame(Frame(record, r.fields(RENDERED)), JPEG_QUALITY) for r in renders]
    t_encode = (time.perf_counter() - t0) / len(poses)
    buf = io.BytesIO()
    writer = TarShardWriter(buf)
    t0 = time.perf_counter()
    for i, fields in enumerate(encoded):
        for name, data in fields:
            writer.add(f"s000000_v00_t{i:04d}.{name}", data)
    writer.close()
    t_write = (time.perf_counter() - t0) / len(poses)
    dirs = pixel_directions(K, res, res).reshape(-1, 3)
    naive_poses = poses[:: max(1, len(poses) // 20)]
    t0 = time.perf_counter()
    for p in naive_poses:
        naive_depth, _ = naive_render_depth(scene, dirs, p)
    t_naive = (time.perf_counter() - t0) / len(naive_poses)
    assert np.allclose(naive_depth.reshape(res, res), renderer.render(naive_poses[-1]).depth, atol=1e-3)

    print(json.dumps({
        "benchmark": "collect",
        "resolution": res,
        "frames": frames,
        "frames_per_s_per_core": round(frames / cpu, 1),
        "frames_per_s_wall": round(frames / wall, 1),
        "render_ms": round(1e3 * t_render, 3),
        "encode_ms": round(1e3 * t_encode, 3),
        "write_ms": round(1e3 * t_write, 3),
        "naive_render_ms": round(1e3 * t_naive, 3),
        "render_speedup_vs_naive": round(t_naive / t_render, 2),
        "boxes_in_scene": int(len(scene.lo)),
        "paper_scale_hours_on_2_cores": round(1.5e6 / (2 * frames / cpu) / 3600, 2),
    }))


if __name__ == "__main__":
    main()

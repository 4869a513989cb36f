"""Co-visibility at a real resolution: one JSON line.

The data: one procedural room, the planner's poses of VIDEOS videos rendered again at 640 x 480
with a Kinect's intrinsics (fx = fy = 525), depth in 16-bit millimetres as collect writes it;
the candidates of `nrc-data shard --window 5 --pairs-per-window 3`. In the same run:
- full_s: the computation before issue 21 (every pair at full resolution, each target's
  decoded depth kept for the whole scene), as the baseline;
- grid_s: the sharder's measure step (a grid of COVISIBILITY_GRID samples along the shorter
  side, target by target, jobs of PAIRS_PER_JOB pairs cached), in this process;
- ratio: full_s / grid_s; max_abs_error and mean_abs_error: the grid's values against the full
  resolution's over every pair (full_quartiles: how the pairs' full-resolution values spread);
- peak_mb: the peak of Python's traced allocations (numpy's included) measuring the scene's
  first half of frames and the whole scene, for both: the baseline's grows with the scene, the
  grid's does not.

    python benchmarks/covisibility.py [--frames 240]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from nrc_data.contract.codecs import JPEG_QUALITY
from nrc_data.contract.fields import DEPTH
from nrc_data.contract.manifest import load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore
from nrc_data.datasets.shard import ShardConfig
from nrc_data.datasets.shard.index import FrameIndex
from nrc_data.datasets.shard.measure import measure
from nrc_data.datasets.shard.plan import plan_candidates, select
from nrc_data.geometry.pairs import covisibility, covisibility_step
from nrc_data.run.executor import LocalExecutor
from nrc_data.sim.scene import make_scene
from nrc_data.sim.render import BoxRenderer
from nrc_data.sources.collect import CollectConfig, class_table, collect

W, H, F, SEED, VIDEOS = 640, 480, 525.0, 5, 4


def room_at_640x480(root: Path, frames: int, tmp: Path) -> Path:
    """A frame dataset of scene 0 of seed SEED: the poses of a small collect's videos, rendered
    again at W x H."""
    small = tmp / "poses"
    collect(small, CollectConfig(scenes=1, videos_per_scene=VIDEOS, actions=frames // VIDEOS, seed=SEED, resolution=16))
    rows = FrameIndex.load(small, load_manifest(small)).rows(range(frames // VIDEOS * VIDEOS))
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    renderer = BoxRenderer(make_scene(SEED, 0), K, W, H)

    def rendered():
        for row in rows:
            pose = np.array(row["cam2world"], np.float64).reshape(4, 4)
            out = renderer.render(pose)
            record = frame_record(0, row["video"], row["t"], row["action"], K, pose, W, H)
            yield Frame(record, out.fields(("rgb", "depth")))

    store = FrameStore(root)
    store.claim({"backend": "benchmark", "seed": SEED, "width": W, "height": H})
    store.write_shard(0, rendered(), jpeg_quality=JPEG_QUALITY)
    store.finalize(class_table())
    return root


def full_resolution(data_root: Path, rows: list[dict], pairs: np.ndarray) -> np.ndarray:
    """(P,) co-visibility as the sharder measured it before issue 21 (its measure_scene): every
    target pixel, each decoded depth kept until the scene is done."""
    def camera(row):
        K = np.array([[row["fx"], 0.0, row["cx"]], [0.0, row["fy"], row["cy"]], [0.0, 0.0, 1.0]])
        return K, np.array(row["cam2world"], np.float64).reshape(4, 4)

    depth_cache: dict[int, np.ndarray] = {}
    out = np.zeros(len(pairs), np.float64)
    with FrameReader(data_root) as reader:
        for p, (s, t) in enumerate(pairs):
            if t not in depth_cache:
                depth_cache[t] = reader.frame(rows[t], fields=(DEPTH.name,)).depth
            size = (rows[s]["width"], rows[s]["height"])
            out[p] = covisibility(depth_cache[t], *camera(rows[t]), *camera(rows[s]), size)
    return out


def run_both(data: Path, index: FrameIndex, plan: dict, out: Path, traced: bool) -> dict:
    """Seconds (or traced peak MB) and values of the baseline and the grid on ``plan``'s pairs."""
    def once(fn):
        if traced:
            tracemalloc.start()
        start = time.perf_counter()
        values = fn()
        seconds = time.perf_counter() - start
        figure = tracemalloc.get_traced_memory()[1] / 2**20 if traced else seconds
        if traced:
            tracemalloc.stop()
        return figure, values

    frames = np.unique(np.r_[plan["src"], plan["tgt"]])
    rows = dict(zip(frames.tolist(), index.rows(frames)))  # by frame row, as the baseline's pairs are
    full = once(lambda: full_resolution(data, rows, np.stack([plan["src"], plan["tgt"]], 1)))
    grid = once(lambda: measure(data, out, index, plan, LocalExecutor(1), lambda *_: None))
    return {"full": full, "grid": grid}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=240, help=f"frames of the scene ({VIDEOS} videos)")
    args = ap.parse_args()
    if args.frames < 10 * VIDEOS:
        raise SystemExit(f"covisibility.py: --frames must be at least {10 * VIDEOS} ({VIDEOS} videos of 10)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = room_at_640x480(tmp / "frames", args.frames, tmp)
        index = FrameIndex.load(data, load_manifest(data))
        plan, _ = plan_candidates(index, ShardConfig(window=5, pairs_per_window=3))
        timed = run_both(data, index, plan, tmp / "timed", traced=False)
        half = select(plan, np.isin(plan["tgt"], np.flatnonzero(index.t < args.frames // VIDEOS // 2)))
        peaks = {"half": run_both(data, index, half, tmp / "half", traced=True),
                 "all": run_both(data, index, plan, tmp / "all", traced=True)}
    (full_s, full), (grid_s, grid) = timed["full"], timed["grid"]
    error = np.abs(grid - full)
    print(json.dumps({
        "benchmark": "covisibility", "resolution": f"{W}x{H}", "step": covisibility_step(W, H), "frames": args.frames,
        "pairs": len(full), "full_s": round(full_s, 2), "grid_s": round(grid_s, 2), "ratio": round(full_s / grid_s, 2),
        "max_abs_error": round(float(error.max()), 4), "mean_abs_error": round(float(error.mean()), 5),
        "full_quartiles": [round(float(q), 3) for q in np.quantile(full, [0, 0.25, 0.5, 0.75, 1])],
        "peak_mb": {method: {part: round(peaks[part][method][0], 1) for part in peaks} for method in ("full", "grid")},
        "pairs_half": len(half["src"]),
    }))


if __name__ == "__main__":
    main()

"""Scale rehearsal: collect, shard, verify and one loader epoch at N frames and at N/10, and how
their per-item time and peak memory grow from one to the other: one JSON line.

Both sizes are made of scenes of one shape, the paper's (300 actions a video, 10 videos a
scene) where N/10 holds one such scene (N >= 30,000), else the largest N/10 holds (N = 3,000:
scenes of one video of 300 frames, 1 and 10 of them), so that they differ only in their
number of scenes. Each stage runs as a child process, as a user runs it (the loader epoch as
a small script):

- collect: ``nrc-data collect`` (128 px, --workers W);
- shard: ``nrc-data shard --window 5 --max-angle 30`` (co-visibility measured, --workers W);
- verify: ``nrc-data verify`` of the frames, then of the pairs (samples: frames + pairs);
- loader: one epoch of the train split's pairs, batch 16, 2 workers, every field decoded.

Per stage and size: seconds (wall, the child's start included; on a shared machine compare
cpu_seconds too, which the load of others does not inflate), items and items per second,
peak RSS in MB (of the stage's largest process, workers included, from wait4) and the bytes of
the dataset it writes (collect, shard) or reads (verify, loader). ``growth``: per stage, the
per-item time at N over at N/10 and the peak RSS at N over at N/10 (and the same ratio of CPU
time per item, which tells growth from the load of others on a shared machine). Goals: every stage's time
ratio at most 1.1, and the peak RSS of collect, verify and the loader not growing (ratio at
most 1.1). pyarrow's default allocator (mimalloc) holds a varying 0-45 MB beyond what is in use,
from one run to the next of the same work; ``--arrow-pool system`` takes that noise out of the
RSS figures, to see what grows with N.

    python benchmarks/scale.py --frames 150000 [--out DIR] [--workers 2] [--arrow-pool system]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("collect", "shard", "verify", "loader")
UNITS = {"collect": "frames", "shard": "pairs", "verify": "samples", "loader": "pairs"}
RSS_NOT_GROWING = ("collect", "verify", "loader")
GOAL_RATIO = 1.1
ARROW_POOLS = ("default", "system", "jemalloc", "mimalloc")
PAPER_ACTIONS, PAPER_VIDEOS = 300, 10

LOADER_EPOCH = """
import sys
from nrc_data.loading import make_loader
loader = make_loader(sys.argv[1], batch_size=int(sys.argv[2]), num_workers=2, split="train")
print(sum(len(batch["__key__"]) for batch in loader))
"""


def shape(frames: int, smallest: int) -> dict:
    """Scenes, videos per scene and actions giving about ``frames`` frames: scenes of the paper's
    shape, or of the largest shape the ``smallest`` size holds, so that sizes differ only in
    their number of scenes."""
    actions = min(PAPER_ACTIONS, smallest)
    videos = max(1, min(PAPER_VIDEOS, smallest // actions))
    return {"scenes": max(1, round(frames / (videos * actions))), "videos_per_scene": videos, "actions": actions}


def run_child(stage: str, cmd: list[str], env: dict) -> tuple[float, float, float, str]:
    """Run ``cmd``; (seconds, CPU seconds, peak RSS in MB of its largest process, stdout), its
    reaped workers included. Exits naming ``stage``, with the child's last line of stderr, if it
    fails."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, env=env)
        _, status, usage = os.wait4(proc.pid, 0)  # the child's own rusage, its reaped workers' included
        seconds = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0), err.seek(0)
        if proc.returncode != 0:
            last = (err.read().strip().splitlines() or ["(no output)"])[-1]
            raise SystemExit(f"benchmarks/scale.py: the {stage} stage failed (exit {proc.returncode}): {last}")
        cpu = usage.ru_utime + usage.ru_stime
        return seconds, cpu, usage.ru_maxrss / 1024.0, out.read()  # ru_maxrss: kB on Linux


def tree_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def measure_size(root: Path, s: dict, workers: int, resolution: int, batch: int, env: dict) -> dict:
    """The four stages at one size (``shape``), into ``root``; the children get ``env``."""
    cli = [sys.executable, "-c", "from cli.data import main; main()"]
    data, pairs = root / "frames", root / "pairs"
    figures: dict = {"shape": s}

    collect = [*cli, "collect", "--out", str(data), "--scenes", str(s["scenes"]), "--videos-per-scene",
               str(s["videos_per_scene"]), "--actions", str(s["actions"]), "--resolution", str(resolution),
               "--workers", str(workers), "--no-progress"]
    seconds, cpu, rss, _ = run_child("collect", collect, env)
    n_frames = _manifest(data)["counts"]["frames"]
    figures["collect"] = stage_figures("collect", seconds, cpu, rss, n_frames, tree_bytes(data))

    shard = [*cli, "shard", str(data), "--out", str(pairs), "--window", "5", "--max-angle", "30",
             "--workers", str(workers), "--no-progress"]
    seconds, cpu, rss, _ = run_child("shard", shard, env)
    n_pairs = _manifest(pairs)["counts"]["pairs"]
    figures["shard"] = stage_figures("shard", seconds, cpu, rss, n_pairs, tree_bytes(pairs))

    seconds = cpu = rss = 0.0
    for dataset in (data, pairs):
        t, c, r, _ = run_child("verify", [*cli, "verify", str(dataset)], env)
        seconds, cpu, rss = seconds + t, cpu + c, max(rss, r)
    figures["verify"] = stage_figures("verify", seconds, cpu, rss, n_frames + n_pairs,
                                      tree_bytes(data) + tree_bytes(pairs))

    seconds, cpu, rss, out = run_child("loader", [sys.executable, "-c", LOADER_EPOCH, str(pairs), str(batch)], env)
    figures["loader"] = stage_figures("loader", seconds, cpu, rss, int(out.split()[-1]), tree_bytes(pairs / "train"))
    return figures


def stage_figures(name: str, seconds: float, cpu: float, rss: float, items: int, on_disk: int) -> dict:
    return {"seconds": round(seconds, 2), "cpu_seconds": round(cpu, 2), UNITS[name]: items,
            f"{UNITS[name]}_per_s": round(items / seconds, 1), "peak_rss_mb": round(rss, 1), "bytes_on_disk": on_disk}


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def growth(small: dict, large: dict) -> dict:
    out = {}
    for name in STAGES:
        a, b = small[name], large[name]
        per_item, cpu_per_item = ((b[key] / b[UNITS[name]]) / (a[key] / a[UNITS[name]])
                                  for key in ("seconds", "cpu_seconds"))
        out[name] = {"time_per_item": round(per_item, 3), "peak_rss": round(b["peak_rss_mb"] / a["peak_rss_mb"], 3),
                     "cpu_time_per_item": round(cpu_per_item, 3)}
    return out


def goals(grown: dict) -> dict:
    met = {f"{name}_time_per_item_at_most_{GOAL_RATIO}": grown[name]["time_per_item"] <= GOAL_RATIO for name in STAGES}
    met.update({f"{name}_peak_rss_not_growing": grown[name]["peak_rss"] <= GOAL_RATIO for name in RSS_NOT_GROWING})
    return met


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, required=True, help="N: the larger size, in frames (the smaller is N/10)")
    ap.add_argument("--out", type=Path, default=None, help="keep the datasets here (default: a temporary folder)")
    ap.add_argument("--workers", type=int, default=2, help="processes for collect and shard")
    ap.add_argument("--resolution", type=int, default=128, help="image width and height (the paper: 128)")
    ap.add_argument("--batch-size", type=int, default=16, help="the loader's batch")
    ap.add_argument("--arrow-pool", choices=ARROW_POOLS, default="default",
                    help="pyarrow's allocator in the stages (ARROW_DEFAULT_MEMORY_POOL); default: pyarrow's own")
    args = ap.parse_args()
    if args.frames < 100:
        raise SystemExit(f"benchmarks/scale.py: --frames must be at least 100 (N/10 frames hold a window of 5), "
                         f"got {args.frames}")
    if min(args.workers, args.batch_size) < 1 or args.resolution < 8:
        raise SystemExit("benchmarks/scale.py: --workers and --batch-size must be at least 1, --resolution at least 8")
    if args.out is not None and args.out.exists() and any(args.out.iterdir()):
        raise SystemExit(f"benchmarks/scale.py: --out {args.out}: not empty; the rehearsal measures runs from scratch")
    root = args.out or Path(tempfile.mkdtemp(prefix="nrc-scale-"))
    env = dict(os.environ)
    if args.arrow_pool != "default":
        env["ARROW_DEFAULT_MEMORY_POOL"] = args.arrow_pool
    try:
        sizes = {}
        for frames in (args.frames // 10, args.frames):
            sizes[str(frames)] = measure_size(root / f"n{frames}", shape(frames, args.frames // 10), args.workers,
                                              args.resolution, args.batch_size, env)
    finally:
        if args.out is None:
            shutil.rmtree(root, ignore_errors=True)
    small, large = sizes[str(args.frames // 10)], sizes[str(args.frames)]
    grown = growth(small, large)
    met = goals(grown)
    print(json.dumps({"benchmark": "scale", "frames": args.frames, "workers": args.workers,
                      "resolution": args.resolution, "arrow_pool": args.arrow_pool, "sizes": sizes,
                      "growth": grown, "goals": met, "all_goals_met": all(met.values())}))


if __name__ == "__main__":
    main()

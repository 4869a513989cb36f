"""Importing NYU Depth v2 (``--format nyu``), one JSON line.

The file: FRAMES images at NYU's 640 x 480 in the official layout (``tests/nyu_files.py``'s
writer; 894 class names, 4 images a scene), random labels of 40 classes with 4 instance numbers
each (real label maps compress better: the PNGs here are a worst case). In the same run:
- instances: ``instance_map`` (one bincount of the (label, instance) pairs) against the sort
  of every labelled pixel it replaced (``np.unique`` with ``return_inverse``), best of ROUNDS,
  ms a frame, their ratio (above 1: the bincount is faster) and whether the two agree;
- ingest: the whole import on one worker, frames/s.

    python benchmarks/nyu_import.py [--frames 100 --rounds 20]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nrc_data.sources.formats import ingest
from nrc_data.sources.formats.nyu import instance_map

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from nyu_files import nyu_arrays, write_labeled  # noqa: E402  (the tests' writer of the official layout)


def sorted_pairs(labels: np.ndarray, instances: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """The baseline: the labelled pixels' (label, instance) pairs sorted (np.unique)."""
    labelled = labels > 0
    pairs = labels.astype(np.int64) * 65536 + instances
    present, inverse = np.unique(pairs[labelled], return_inverse=True)
    ids = np.zeros(labels.shape, np.uint16)
    ids[labelled] = inverse.reshape(-1) + 1
    return ids, (present // 65536).tolist()


def best_ms(fn, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    arrays = nyu_arrays(n=args.frames, size=(480, 640))
    arrays["labels"] = rng.integers(0, 41, arrays["labels"].shape).astype(np.uint16)
    arrays["instances"] = rng.integers(0, 4, arrays["instances"].shape).astype(np.uint8)
    labels, numbers = arrays["labels"][0], arrays["instances"][0]
    ours, theirs = instance_map(labels, numbers), sorted_pairs(labels, numbers)
    bincount_ms = best_ms(lambda: instance_map(labels, numbers), args.rounds)
    sort_ms = best_ms(lambda: sorted_pairs(labels, numbers), args.rounds)
    with tempfile.TemporaryDirectory() as tmp:
        path = write_labeled(Path(tmp) / "nyu_depth_v2_labeled.mat", arrays, names=[f"class{i}" for i in range(894)],
                             scenes=[f"scene_{i // 4:04d}" for i in range(args.frames)])
        start = time.perf_counter()
        ingest("nyu", path, Path(tmp) / "out")
        seconds = time.perf_counter() - start
    print(json.dumps({"benchmark": "nyu_import", "frames": args.frames, "size": [640, 480],
                      "instances": {"bincount_ms": round(bincount_ms, 2), "sort_ms": round(sort_ms, 2),
                                    "ratio": round(sort_ms / bincount_ms, 2),
                                    "agree": bool(np.array_equal(ours[0], theirs[0]) and ours[1] == theirs[1])},
                      "ingest": {"seconds": round(seconds, 2), "frames_per_s": round(args.frames / seconds, 2)}}))


if __name__ == "__main__":
    main()

"""Where one loader worker's time goes, per pair: one JSON line (us a pair, each the best of
--rounds interleaved runs).

- decode_limit_us: the decode limit (the same images decoded in a tight loop, fresh arrays);
- decode_into_batches_us: the same loop writing into a ring of batch buffers like a worker's;
- worker_from_memory_us: one worker whose samples come from memory, in order (no reading,
  no shuffle): decoding into its slabs, Python around the decoders, torch's worker loop;
- worker_from_memory_shuffled_us: the same, through the shuffle buffer;
- worker_us: the loader as it is (shards read from disk and walked, then shuffled).

    python benchmarks/loader_breakdown.py [--rounds 4]
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing
import tempfile
import time
from pathlib import Path

import webdataset as wds

from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.loading.bench import decode_limit_pairs_per_s
from nrc_data.loading.dataset import LoaderConfig, PairLoader, PairStream
from nrc_data.loading.shards import resolve_shards
from nrc_data.loading.stages import read_samples
from nrc_data.sources.collect import CollectConfig, collect

BATCH, BATCHES = 16, 150


class FromMemory(PairStream):
    """A PairStream whose encoded samples come from a list in memory."""

    def __init__(self, urls, cfg, samples, shuffle):
        super().__init__(urls, cfg)
        self.samples, self.shuffled = samples, shuffle

    def resampled_samples(self, rng, pairs, watch):  # no shard is read: the watch hears nothing
        stream = itertools.cycle(self.samples)
        return wds.shuffle(1000, initial=1000, rng=rng)(stream) if self.shuffled else stream


def worker_us_per_pair(stream: PairStream) -> float:
    it = iter(PairLoader(stream, num_workers=1))
    next(it)  # worker start-up
    start, n = time.perf_counter(), 0
    for batch in it:
        n += len(batch["__key__"])
    return (time.perf_counter() - start) / n * 1e6


def make_pairs(tmp: Path) -> None:
    collect(tmp / "frames", CollectConfig(scenes=3, videos_per_scene=2, actions=150, resolution=128))
    shard(tmp / "frames", tmp / "pairs", ShardConfig(window=5, split=(("train", 1.0),), pairs_per_shard=200))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args()
    if args.rounds < 1:
        raise SystemExit(f"benchmarks/loader_breakdown.py: --rounds must be at least 1, got {args.rounds}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        child = multiprocessing.get_context("spawn").Process(target=make_pairs, args=(tmp,))  # a fresh heap here
        child.start()
        child.join()
        if child.exitcode != 0:
            raise SystemExit(f"making the benchmark's dataset failed (exit code {child.exitcode})")
        pairs = tmp / "pairs"
        urls, _ = resolve_shards(pairs)
        samples = list(read_samples(urls))
        cfg = LoaderConfig(batch_size=BATCH, epoch_pairs=BATCH * (BATCHES + 1))
        runs = {
            "decode_limit_us": lambda: 1e6 / decode_limit_pairs_per_s(pairs, 800),
            "decode_into_batches_us": lambda: 1e6 / decode_limit_pairs_per_s(pairs, 800, BATCH),
            "worker_from_memory_us": lambda: worker_us_per_pair(FromMemory(urls, cfg, samples, shuffle=False)),
            "worker_from_memory_shuffled_us": lambda: worker_us_per_pair(FromMemory(urls, cfg, samples, shuffle=True)),
            "worker_us": lambda: worker_us_per_pair(PairStream(urls, cfg)),
        }
        best = {name: float("inf") for name in runs}
        for _ in range(args.rounds):
            for name, run in runs.items():
                best[name] = min(best[name], run())
    print(json.dumps({"benchmark": "loader_breakdown", "resolution": 128, "batch_size": BATCH, "rounds": args.rounds,
                      **{name: round(v, 1) for name, v in best.items()},
                      "into_batches_vs_limit": round(best["decode_limit_us"] / best["decode_into_batches_us"], 3),
                      "worker_vs_limit": round(best["decode_limit_us"] / best["worker_us"], 3)}))


if __name__ == "__main__":
    main()

"""Loader throughput: one JSON line.

pairs/s with 0, 1 and 2 DataLoader workers (batch 16, no rays; and 1 worker with 128 rays per
pair), and two ratios for one worker measured in the same run (each figure the best of
--rounds interleaved runs):
- ratio_vs_decode_limit: the loader over decoding the same encoded images in a tight loop
  in one process (the cost of tar parsing, shuffling and collation);
- ratio_vs_naive: over a per-file loader (PNG files and json read one by one with PIL);
- ratio_exact_vs_resampled: exact epochs (pairs read by offset, the default) over resampled
  shards (read whole), without rays and with 128 per pair;
``epochs``: --epochs epochs of --batches batches with 2 workers, started anew every epoch
against kept (persistent), their ratio and the cost of one restart; and ``coverage``: per
epoch, the share of its pairs that are distinct, exact and resampled.

    python benchmarks/loader.py [--batches 60] [--rounds 3] [--epochs 4]
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing
import resource
import tempfile
from pathlib import Path

import numpy as np
import torch
import webdataset as wds

from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.loading.bench import bench_epochs, bench_loader, epoch_coverage, loader_pairs_per_s
from nrc_data.sources.collect import CollectConfig, collect


class PerFilePairs(torch.utils.data.Dataset):
    """The naive baseline: one directory per pair, each image a PNG file, read with PIL."""

    def __init__(self, root: Path):
        self.dirs = sorted(p for p in root.iterdir() if p.is_dir())

    def __len__(self):
        return len(self.dirs)

    def __getitem__(self, i):
        from PIL import Image  # pillow comes with `make bench`; imported here so that bad options fail without it

        d = self.dirs[i]
        out = {}
        for name in ("src", "tgt"):
            out[name] = torch.from_numpy(np.asarray(Image.open(d / f"{name}.png"), np.float32).transpose(2, 0, 1) / 255)
        for name in ("src_depth", "tgt_depth", "src_inst", "tgt_inst"):
            out[name] = torch.from_numpy(np.asarray(Image.open(d / f"{name}.png")).astype(np.int64))
        record = json.loads((d / "pair.json").read_text())
        out["src_cam2world"] = torch.tensor(record["src_cam2world"])
        return out


def export_per_file(pairs_dir: Path, out: Path) -> None:
    from PIL import Image

    for tar in sorted((pairs_dir / "train").glob("*.tar")):
        for s in wds.WebDataset(str(tar), shardshuffle=False):
            d = out / s["__key__"]
            d.mkdir(parents=True)
            for name in ("src", "tgt"):
                Image.open(io.BytesIO(s[f"{name}.jpg"])).save(d / f"{name}.png")
            for name in ("src_depth", "tgt_depth", "src_inst", "tgt_inst"):
                (d / f"{name}.png").write_bytes(s[f"{name}.png"])
            (d / "pair.json").write_bytes(s["json"])


def naive_pairs_per_s(root: Path, batches: int, batch_size: int) -> float:
    import time

    loader = torch.utils.data.DataLoader(PerFilePairs(root), batch_size=batch_size, num_workers=1, shuffle=True)
    n, it = 0, iter(loader)
    next(it)
    start = time.perf_counter()
    for i, batch in enumerate(it):
        if i >= batches:
            break
        n += len(batch["src"])
    return n / (time.perf_counter() - start)


def make_datasets(tmp: Path) -> None:
    # 4 scenes: ~1100 train pairs, so that --batches 60 of 16 fit in one exact epoch (no restart between)
    collect(tmp / "frames", CollectConfig(scenes=4, videos_per_scene=2, actions=150, resolution=128))
    shard(tmp / "frames", tmp / "pairs", ShardConfig(window=5, split=(("train", 1.0),), pairs_per_shard=200))
    export_per_file(tmp / "pairs", tmp / "files")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=4, help="epochs of --batches for the restart figures")
    args = ap.parse_args()
    if min(args.batches, args.batch_size, args.rounds) < 1 or args.epochs < 2:
        raise SystemExit(f"benchmarks/loader.py: --batches, --batch-size and --rounds must be at least 1 and --epochs "
                         f"at least 2, got {args.batches}, {args.batch_size}, {args.rounds}, {args.epochs}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # Made in a child process: this one then measures with a heap and caches as fresh as
        # a training job's (after collecting here, the decode limit read ~15% slower).
        child = multiprocessing.get_context("spawn").Process(target=make_datasets, args=(tmp,))
        child.start()
        child.join()
        if child.exitcode != 0:
            raise SystemExit(f"making the benchmark's datasets failed (exit code {child.exitcode})")
        pairs = tmp / "pairs"
        figures = bench_loader(pairs, args.batches, args.batch_size, (0, 1, 2), args.rounds)
        with_rays = one = naive = resampled = resampled_rays = 0.0
        for _ in range(args.rounds):  # the naive loader and resampled epochs interleaved with ours
            with_rays = max(with_rays, loader_pairs_per_s(pairs, 1, args.batches, args.batch_size, rays=128))
            resampled_rays = max(resampled_rays, loader_pairs_per_s(pairs, 1, args.batches, args.batch_size, rays=128,
                                                                    sampling="resample"))
            one = max(one, loader_pairs_per_s(pairs, 1, args.batches, args.batch_size))
            resampled = max(resampled, loader_pairs_per_s(pairs, 1, args.batches, args.batch_size, sampling="resample"))
            naive = max(naive, naive_pairs_per_s(tmp / "files", args.batches, args.batch_size))
        epochs = bench_epochs(pairs, 2, args.epochs, args.batches, args.batch_size, args.rounds)
        coverage = {sampling: epoch_coverage(pairs, sampling, args.batch_size) for sampling in ("exact", "resample")}
    print(json.dumps({
        "benchmark": "loader", "resolution": 128, **figures,
        "pairs_per_s_1_worker_128_rays": round(with_rays, 1),
        "resampled_pairs_per_s_1_worker": round(resampled, 1),
        "ratio_exact_vs_resampled": round(one / resampled, 3),
        "ratio_exact_vs_resampled_128_rays": round(with_rays / resampled_rays, 3),
        "naive_pairs_per_s": round(naive, 1),
        "ratio_vs_naive": round(one / naive, 2),
        "epochs": epochs,
        "coverage": coverage,
        "main_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }))


if __name__ == "__main__":
    main()

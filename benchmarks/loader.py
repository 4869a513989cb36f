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
against kept (persistent), their ratio and the cost of one restart; ``coverage``: per epoch,
the share of its pairs that are distinct, exact and resampled; and ``remote``: the pairs
served over HTTP on 127.0.0.1 (the tests' server, tests/servers.py): one worker's pairs/s from
a warm cache against the local files (the same order: shuffle_block 16), and a cold cache's
fill in MB/s (every train shard fetched, checked and renamed, as a reader fetches them ahead:
FETCH_THREADS at once; and one at a time, as the plain download goes) against a plain download
of the same bytes (urllib into files, one after another), with the CPU each takes (the sha256
check is most of what a fill costs over a download).

    python benchmarks/loader.py [--batches 60] [--rounds 3] [--epochs 4]
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import multiprocessing
import resource
import shutil
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import torch
import webdataset as wds

from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.loading.bench import bench_epochs, bench_loader, epoch_coverage, loader_pairs_per_s
from nrc_data.loading.cache import ShardCache
from nrc_data.loading.prefetch import FETCH_THREADS, Prefetch
from nrc_data.loading.shards import find_shards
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
    loader = torch.utils.data.DataLoader(PerFilePairs(root), batch_size=batch_size, num_workers=1, shuffle=True)
    n, it = 0, iter(loader)
    next(it)
    start = time.perf_counter()
    for i, batch in enumerate(it):
        if i >= batches:
            break
        n += len(batch["src"])
    return n / (time.perf_counter() - start)


def load_servers():
    """tests/servers.py, the tests' HTTP server (the benchmarks run from a checkout)."""
    spec = importlib.util.spec_from_file_location("servers", Path(__file__).resolve().parents[1] / "tests" / "servers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cache_fill_s(shards: list, cache_dir: Path, threads: int = FETCH_THREADS) -> tuple[float, float]:
    """Wall and CPU seconds to fetch ``shards`` into an empty cache as a reader does
    (prefetch.Prefetch), ``threads`` at once."""
    shutil.rmtree(cache_dir, ignore_errors=True)
    start, cpu = time.perf_counter(), time.process_time()
    prefetch = Prefetch(ShardCache(cache_dir), ([shard] for shard in shards), window=2, threads=threads)
    for _ in prefetch:
        pass
    prefetch.close()
    return time.perf_counter() - start, time.process_time() - cpu


def plain_download_s(urls: list[str], out: Path) -> tuple[float, float]:
    """Wall and CPU seconds to download ``urls`` into files, one after another."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    start, cpu = time.perf_counter(), time.process_time()
    for i, url in enumerate(urls):
        with urllib.request.urlopen(url) as answer, open(out / f"{i}.tar", "wb") as f:
            shutil.copyfileobj(answer, f, 1 << 20)
    return time.perf_counter() - start, time.process_time() - cpu


def bench_remote(pairs: Path, tmp: Path, batches: int, batch_size: int, rounds: int, passes: int = 10) -> dict:
    """The ``remote`` figures (see the module's docstring), each the best of ``rounds``
    interleaved runs; a cold fill is ``passes`` fills of the train shards, the plain download
    as many downloads. CPU: this process's (the server's threads included: the same for each),
    in the fastest run."""
    server = load_servers().FileServer(pairs)
    try:
        found = find_shards(server.url)
        shards = [found.remote[url] for url in found.urls]
        mb = passes * sum(shard.bytes for shard in shards) / 1e6
        cache = tmp / "cache"
        cache_fill_s(shards, cache)  # warm, for the loader's figures
        fetches = {"cold_cache": lambda: cache_fill_s(shards, tmp / "cold"),
                   "cold_cache_1_thread": lambda: cache_fill_s(shards, tmp / "cold", 1),
                   "plain_download": lambda: plain_download_s(found.urls, tmp / "plain")}
        warm = local = 0.0
        fastest = {name: (float("inf"), 0.0) for name in fetches}  # (wall, cpu) seconds of all passes
        for _ in range(rounds):
            warm = max(warm, loader_pairs_per_s(server.url, 1, batches, batch_size, cache_dir=cache))
            local = max(local, loader_pairs_per_s(pairs, 1, batches, batch_size, shuffle_block=16))
            for name, fetch in fetches.items():
                wall, cpu = np.sum([fetch() for _ in range(passes)], axis=0)
                fastest[name] = min(fastest[name], (wall, cpu))
    finally:
        server.stop()
    plain = fastest["plain_download"][0]
    return {"shards": len(shards), "mb_per_pass": round(mb / passes, 1), "passes": passes,
            "warm_cache_pairs_per_s": round(warm, 1), "local_pairs_per_s": round(local, 1),
            "ratio_warm_cache_vs_local": round(warm / local, 3),
            **{f"{name}_mb_per_s": round(mb / wall, 1) for name, (wall, _) in fastest.items()},
            "ratio_cold_cache_vs_plain_download": round(plain / fastest["cold_cache"][0], 3),
            "ratio_cold_cache_1_thread_vs_plain_download": round(plain / fastest["cold_cache_1_thread"][0], 3),
            "cpu_ms_per_pass": {name: round(1000 * cpu / passes, 1) for name, (_, cpu) in fastest.items()}}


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
        remote = bench_remote(pairs, tmp, args.batches, args.batch_size, args.rounds)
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
        "remote": remote,
        "main_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }))


if __name__ == "__main__":
    main()

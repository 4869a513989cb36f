"""Does NRC find categories? Train a recipe for a fixed time (or steps) on a fixed procedural
dataset and score its codes against every baseline on the dataset's test scenes: one JSON line.

The protocol, fixed before any tuning (tuning used another seed's dataset):
- data: `nrc-data collect` of SCENES scenes x 4 videos x 100 actions at 128 px with seed 2026,
  sharded with `--window 5 --max-angle 30 --split train=0.8,test=0.2` (scenes disjoint);
  training reads only the train split, and only images and camera poses;
- evaluation: `nrc-model segment` on EVAL_FRAMES frames evenly spaced over the test scenes,
  protocol `all` (every pixel with an instance: all 19 furniture categories count, which the
  paper's THOR list would cut to 15), seed 0;
- curves: the category scores of NRC at checkpoints along the run, on CURVE_FRAMES of them
  (DIR/run-.../quality_curves.png draws them, with each baseline's final score as a level).

    python benchmarks/quality.py [--minutes 20 | --steps N] [--out DIR] [--preset small] [--config C] [--scenes 60]
                                 [--device cuda] [--init-from WEIGHTS] [--pairing window] [--min-baseline M]

DIR (default: a temporary folder) keeps the data between runs (collect and shard resume and
refuse other arguments); the run directory DIR/run-<preset>-<minutes>m (-<N>steps with
--steps; -<C's name> with --config, train's JSON of overrides) is trained afresh. ``--steps``
budgets optimizer steps instead of the wall clock: the same run whatever the machine's speed.
With --init-from (what train's --init-from takes: a ResNet34's weights need --preset paper), a
second run, DIR/run-...-init-<WEIGHTS' name>, trains from them with the same settings and
budget, and the line gains its figures ("init") and its NRC scores minus the run from
scratch's ("init_minus_scratch"): pretrained against scratch in one command.
``--pairing`` and ``--min-baseline`` shard the same frames otherwise (DIR/data/pairs-<options>,
the run's name ending in the same -<options>): the frames are shared, the pairs and runs not.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.run.executor import ExecutorConfig
from nrc_data.run.fileio import sha256_file, write_bytes_atomic
from nrc_data.run.lock import output_lock
from nrc_data.sources.collect import CollectConfig, collect
from nrc_model.checkpoint import load_encoder
from nrc_model.configs import PRESETS, model_config, resolve_config
from nrc_model.eval.codes import frames_with_codes, load_model
from nrc_model.eval.configs import SegmentConfig
from nrc_model.eval.figures import plot_panels, png
from nrc_model.eval.frames import select_frames
from nrc_model.eval.protocol import frame_truth
from nrc_model.eval.segment import MethodScores, segment
from nrc_model.model import NRC
from nrc_model.train import train

SEED, VIDEOS, ACTIONS, RESOLUTION = 2026, 4, 100, 128
SPLIT = (("train", 0.8), ("test", 0.2))
PROTOCOL, EVAL_FRAMES, CURVE_FRAMES, CURVE_POINTS = "all", 300, 100, 8
SCORES = ("ari", "fg_ari", "ari_class", "fg_ari_class", "category_nmi", "category_nmi_fg")


def pair_options(pairing: str, min_baseline: float | None) -> tuple[str, ShardConfig]:
    """The shard settings of the protocol with these pair options, and the name their pairs
    are kept under: "pairs" for the protocol's own, else with the options that differ
    ("pairs-min-baseline-0.2"), so that runs of other pair options never share a cache."""
    cfg = ShardConfig(pairing=pairing, window=5, max_angle=30.0, min_baseline=min_baseline, split=SPLIT, seed=SEED)
    differ = [pairing] if pairing != "window" else []
    differ += [f"min-baseline-{min_baseline:g}"] if min_baseline is not None else []
    return "-".join(["pairs", *differ]), cfg


def make_data(root: Path, scenes: int, pairs_name: str = "pairs",
              pairs_cfg: ShardConfig | None = None) -> tuple[Path, Path]:
    """The benchmark's frame and pair datasets under ``root`` (made once, then reused; the
    bytes do not depend on the worker count): ROOT/frames, ROOT/``pairs_name`` sharded with
    ``pairs_cfg`` (default: the protocol's)."""
    frames, pairs = root / "frames", root / pairs_name
    local = ExecutorConfig(workers=max(1, min(16, os.cpu_count() or 1)))
    collect(frames, CollectConfig(scenes=scenes, videos_per_scene=VIDEOS, actions=ACTIONS, seed=SEED,
                                  resolution=RESOLUTION), executor=local)
    shard(frames, pairs, pairs_cfg or pair_options("window", None)[1], executor=local)
    return frames, pairs


def nrc_scores(checkpoint: Path, frames: Path, rows: list[dict]) -> dict:
    """NRC's scores alone (no baselines): a point of the curves."""
    model = load_model(checkpoint)
    scores = MethodScores(shared_labels=True)
    for frame, codes in frames_with_codes(model, frames, rows, ("inst",)):
        scores.add(frame.key, frame_truth(frame, PROTOCOL), codes)
    summary = scores.summary()
    return {"active_codes": model.codebook.active_codes(), **{k: summary[k] for k in SCORES}}


def rounded(scores: dict) -> dict:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in scores.items()}


class Clock:
    """Stops training after ``minutes`` of wall clock (never, without minutes: a step budget);
    logs the training rows."""

    def __init__(self, minutes: float | None):
        self.seconds, self.start, self.rows = None if minutes is None else minutes * 60, time.monotonic(), []

    def __call__(self, row: dict) -> bool:
        self.rows.append(row)
        return self.seconds is not None and time.monotonic() - self.start >= self.seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    budget = ap.add_mutually_exclusive_group()
    budget.add_argument("--minutes", type=float, default=None, help="training budget, wall clock (default: 20)")
    budget.add_argument("--steps", type=int, default=None, help="training budget in optimizer steps, instead")
    ap.add_argument("--out", type=Path, default=None, help="keeps the data and the run (default: a temporary folder)")
    ap.add_argument("--preset", default="small", choices=sorted(PRESETS))
    ap.add_argument("--config", type=Path, default=None, help="JSON of TrainConfig overrides, as train's --config")
    ap.add_argument("--scenes", type=int, default=60, help="scenes of the dataset (80%% train, 20%% test)")
    ap.add_argument("--workers", type=int, default=2, help="loader workers")
    ap.add_argument("--curve-every", type=int, default=500, help="steps between the checkpoints the curves score")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--data-only", action="store_true", help="make (or check) the dataset under --out, then stop")
    ap.add_argument("--init-from", type=Path, default=None,
                    help="also train from these weights (as train's --init-from) and compare with scratch")
    ap.add_argument("--pairing", default="window", choices=["window", "nearest"], help="nrc-data shard's --pairing")
    ap.add_argument("--min-baseline", type=float, default=None, help="nrc-data shard's --min-baseline (default: none)")
    args = ap.parse_args()
    if args.minutes is None and args.steps is None:
        args.minutes = 20.0
    if (args.steps is None and not args.minutes > 0) or (args.steps is not None and args.steps < 1) \
            or args.scenes < 5 or args.curve_every < 1:
        sys.exit("quality.py: need --minutes > 0 or --steps >= 1, --scenes >= 5 (a test split needs scenes), "
                 "--curve-every >= 1")
    for path in (args.config, args.init_from):
        if path and not path.is_file():
            sys.exit(f"quality.py: {path}: no such file")
    try:
        pair_options(args.pairing, args.min_baseline)
    except ValueError as e:  # ShardConfig's: the setting's field named, as nrc-data's option
        sys.exit(f"quality.py: {str(e).replace('`min_baseline`', '--min-baseline')}")
    out = args.out or Path(tempfile.mkdtemp(prefix="nrc-quality-"))
    try:
        if args.init_from:  # weights that do not fit are refused now, not after the run from scratch
            cfg = resolve_config({"preset": args.preset}, str(args.config) if args.config else None)
            load_encoder(NRC(model_config(cfg)), args.init_from)
        with output_lock(out, "benchmarks/quality.py"):  # a second run would delete this one's run
            benchmark(args, out)
    except ValueError as e:  # DatasetError and DirectoryBusy too: another run on --out, a bad --config
        sys.exit(f"quality.py: {e}")


def benchmark(args, out: Path) -> None:
    pairs_name, pairs_cfg = pair_options(args.pairing, args.min_baseline)
    frames, pairs = make_data(out / "data", args.scenes, pairs_name, pairs_cfg)
    if args.data_only:
        return
    budget = f"{args.steps}steps" if args.steps else f"{args.minutes:g}m"
    options = pairs_name.removeprefix("pairs")  # the pair options' part of the name, if they differ
    name = f"run-{args.preset}-{budget}{'-' + args.config.stem if args.config else ''}{options}"
    scratch = measure(args, frames, pairs, out / name, init_from=None)
    line = {"benchmark": "quality", "preset": args.preset, "config": str(args.config) if args.config else None,
            **scratch, "protocol": PROTOCOL,
            "pairs": {"dir": str(pairs), "pairing": args.pairing, "min_baseline": args.min_baseline,
                      "train": json.loads((pairs / "manifest.json").read_text())["counts"]["train"]}}
    if args.init_from:
        init = measure(args, frames, pairs, out / f"{name}-init-{args.init_from.stem}", init_from=args.init_from)
        init["methods"] = {"nrc": init["methods"]["nrc"]}  # the baselines' scores are the scratch run's
        line["init"] = {"init_from": str(args.init_from), "init_sha256": sha256_file(args.init_from), **init}
        line["init_minus_scratch"] = {"psnr_last": round(init["psnr_last"] - scratch["psnr_last"], 3),
                                      **{k: round(init["methods"]["nrc"][k] - scratch["methods"]["nrc"][k], 4)
                                         for k in SCORES}}
    print(json.dumps(line))


def measure(args, frames: Path, pairs: Path, run: Path, init_from: Path | None) -> dict:
    """Train the run directory ``run`` afresh (its encoder from ``init_from``, if given) for the
    budget, then score it (the curve's checkpoints, then the last): its figures for the line."""
    shutil.rmtree(run, ignore_errors=True)
    # A time budget: train "forever" and let the clock stop it.
    cfg = resolve_config({"shards": str(pairs), "out": str(run), "preset": args.preset, "steps": args.steps or 10**9,
                          "checkpoint_every": args.curve_every, "workers": args.workers, "device": args.device,
                          "init_from": str(init_from) if init_from else None},
                         str(args.config) if args.config else None)
    clock = Clock(args.minutes)
    last = train(cfg, stop=clock, note=lambda line: print(f"quality.py: {line}", file=sys.stderr))
    budget_s = time.monotonic() - clock.start
    checkpoints = sorted((run / "checkpoints").glob("step-*.pt"))
    keep = np.unique(np.linspace(0, len(checkpoints) - 1, CURVE_POINTS).round().astype(int)) if checkpoints else []
    picked = [checkpoints[i] for i in keep]
    for p in set(checkpoints) - set(picked):
        p.unlink()
    curve_rows = select_frames(frames, pairs, "test", CURVE_FRAMES)
    curve = [rounded({"step": int(p.stem.split("-")[1]), **nrc_scores(p, frames, curve_rows)}) for p in picked]
    device = "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu"
    metrics = segment(SegmentConfig(str(run / "checkpoints" / "last.pt"), str(frames), str(run / "seg"),
                                    split_from=str(pairs), split="test", protocol=PROTOCOL, max_frames=EVAL_FRAMES,
                                    device=device))
    methods = {"nrc": rounded({k: metrics[k] for k in SCORES}),
               **{name: rounded({k: b[k] for k in SCORES}) for name, b in metrics["baselines"].items()}}
    if curve:  # the category scores along the run, each baseline's final score as a level
        panels = [(name, [c["step"] for c in curve], [c[name] for c in curve],
                   {m: methods[m][name] for m in methods if m not in ("nrc", "random")})
                  for name in ("category_nmi_fg", "fg_ari_class", "category_nmi")]
        panels.append(("active_codes", [c["step"] for c in curve], [c["active_codes"] for c in curve], {}))
        write_bytes_atomic(run / "quality_curves.png", png(plot_panels(panels, panel_w=480)))
    return {"budget_s": round(budget_s, 1), "steps": last["step"],
            "active_codes_first": clock.rows[0]["active_codes"], "active_codes_last": last["active_codes"],
            "psnr_last": round(float(np.mean([r["psnr"] for r in clock.rows[-50:]])), 3),
            "checkpoint": str(run / "checkpoints" / "last.pt"), "eval_frames": metrics["frames"],
            "methods": methods, "curve": curve}


if __name__ == "__main__":
    main()

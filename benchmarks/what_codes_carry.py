"""What do a checkpoint's codes carry, and is geometry learned? One JSON line.

For the frames of a split (default: the test scenes), over every pixel with an instance and
over the foreground (not Wall, Floor, Ceiling):
- nmi: NMI of NRC's codes with the class, with the depth (deciles of the true depth) and with
  colour (a global k-means on colour, as many clusters as codes): which of the three the codes
  follow;
- features: NMI with the class (foreground) of a global k-means on the encoder's features, all
  of them and each pyramid level alone (conv1, layer1..3): is category information in the
  features at all, and at which depth of the encoder; beside it the same k-means on colour;
- depth: the rendered depth's mean absolute relative error and its correlation with the truth,
  against a constant per frame (the frame's median true depth): is geometry learned.

    python benchmarks/what_codes_carry.py CKPT --frames DATA --split-from PAIRS [--max-frames 150]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from nrc_model.eval.baselines import GlobalColourKMeans, kmeans
from nrc_model.eval.codes import code_maps, images_tensor, load_model
from nrc_model.eval.depth_order import depth_map
from nrc_model.eval.frames import read_frames, select_frames
from nrc_model.eval.metrics import Contingency, normalized_mutual_info
from nrc_model.eval.protocol import frame_truth

SAMPLES = 20_000  # feature vectors the k-means are fitted on


def nmi(pairs: list[tuple[np.ndarray, np.ndarray]]) -> float:
    counts = Contingency()
    for labels, truth in pairs:
        counts.add(labels, truth)
    return round(normalized_mutual_info(counts.table()[2]), 4)


@torch.no_grad()
def feature_levels(model, frames) -> dict[str, list[np.ndarray]]:
    """Per pyramid level (and all), each frame's features at image size (H, W, C)."""
    w = model.cfg.encoder.width
    levels = {"all": slice(0, 8 * w), "conv1": slice(0, w), "layer1": slice(w, 2 * w), "layer2": slice(2 * w, 4 * w),
              "layer3": slice(4 * w, 8 * w)}
    maps = [model.encode(images_tensor([f], "cpu"))[0].permute(1, 2, 0).numpy() for f in frames]
    up = [cv2.resize(m, f.rgb.shape[1::-1], interpolation=cv2.INTER_NEAREST) for m, f in zip(maps, frames)]
    return {name: [u[..., s].reshape(*u.shape[:2], -1) for u in up] for name, s in levels.items()}


def fitted_labels(vectors: list[np.ndarray], k: int, seed: int = 0) -> list[np.ndarray]:
    """Each frame's (H, W) labels of one k-means fitted on SAMPLES of the pooled vectors."""
    flat = np.concatenate([v.reshape(-1, v.shape[-1]) for v in vectors]).astype(np.float32)
    pick = np.random.default_rng(seed).choice(len(flat), min(SAMPLES, len(flat)), replace=False)
    centres = kmeans(flat[pick], k, seed)[1]
    out = []
    for v in vectors:
        x = v.reshape(-1, v.shape[-1]).astype(np.float32)
        d = (x * x).sum(1)[:, None] - 2 * x @ centres.T + (centres * centres).sum(1)[None]
        out.append(d.argmin(1).reshape(v.shape[:2]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--frames", type=Path, required=True)
    ap.add_argument("--split-from", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-frames", type=int, default=150)
    ap.add_argument("--depth-frames", type=int, default=30, help="frames whose depth is rendered (slow on a CPU)")
    args = ap.parse_args()
    if args.max_frames < 1 or args.depth_frames < 1:
        sys.exit("what_codes_carry.py: need --max-frames >= 1 and --depth-frames >= 1")
    try:
        print(json.dumps(what_codes_carry(args)))
    except ValueError as e:  # DatasetError too: a missing checkpoint, frames or split
        sys.exit(f"what_codes_carry.py: {e}")


def what_codes_carry(args) -> dict:
    model = load_model(args.checkpoint)
    k = model.codebook.active_codes()
    rows = select_frames(args.frames, args.split_from, args.split, args.max_frames)
    frames = read_frames(args.frames, rows, ("inst", "depth"))
    truths = [frame_truth(f, "all") for f in frames]
    codes = code_maps(model, frames)
    colour = GlobalColourKMeans.fit((f.rgb for f in frames), len(frames), k, 100_000, 0)
    colours = [colour.labels(f.rgb) for f in frames]
    valid = [(t.scored & (f.depth > 0)) for t, f in zip(truths, frames)]
    fg = [t.foreground for t in truths]
    edges = np.quantile(np.concatenate([f.depth[v] for f, v in zip(frames, valid)]), np.linspace(0, 1, 11)[1:-1])
    deciles = [np.digitize(f.depth, edges) for f in frames]
    on = lambda maps, truth, masks: [(m[s], t[s]) for m, t, s in zip(maps, truth, masks)]
    classes = [t.classes for t in truths]
    result = {
        "benchmark": "what_codes_carry", "checkpoint": str(args.checkpoint), "frames": len(frames), "codes": k,
        "nmi": {"code_class": nmi(on(codes, classes, valid)), "code_depth": nmi(on(codes, deciles, valid)),
                "code_colour": nmi(on(codes, colours, valid)), "code_class_fg": nmi(on(codes, classes, fg)),
                "code_depth_fg": nmi(on(codes, deciles, fg)), "colour_class_fg": nmi(on(colours, classes, fg))},
        "features_class_nmi_fg": {name: nmi(on(fitted_labels(maps, k), classes, fg))
                                  for name, maps in feature_levels(model, frames).items()},
    }
    result["features_class_nmi_fg"]["colour"] = result["nmi"]["colour_class_fg"]
    rel, rel_constant, pred, true = [], [], [], []
    for f in frames[:: max(1, len(frames) // args.depth_frames)][: args.depth_frames]:
        d, ok = depth_map(model, f, stride=4), f.depth > 0
        rel.append(np.abs(d[ok] - f.depth[ok]) / f.depth[ok])
        rel_constant.append(np.abs(np.median(f.depth[ok]) - f.depth[ok]) / f.depth[ok])
        pred.append(d[ok]), true.append(f.depth[ok])
    pred, true = np.concatenate(pred), np.concatenate(true)
    result["depth"] = {"abs_rel": round(float(np.concatenate(rel).mean()), 4),
                       "abs_rel_constant_per_frame": round(float(np.concatenate(rel_constant).mean()), 4),
                       "correlation": round(float(np.corrcoef(pred, true)[0, 1]), 4),
                       "rendered_sd_m": round(float(pred.std()), 3), "true_sd_m": round(float(true.std()), 3)}
    return result


if __name__ == "__main__":
    main()

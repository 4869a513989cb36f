"""Depth ordering (the paper's protocol): which of two objects is nearer the camera, from the
depth NRC's decoder renders and the segment that best overlaps each object. Only frames with
both a depth map and an instance map can be scored; where none has both, nothing is scored
and the result says so."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from nrc_data.contract.records import Frame, own_view_pose
from nrc_data.geometry.camera import pixel_rays
from nrc_data.run.errors import ConfigError
from nrc_data.run.fileio import check_file_target, write_json_atomic
from nrc_model.eval.baselines import kmeans_labels
from nrc_model.eval.codes import frames_with_codes, load_model
from nrc_model.eval.configs import DepthOrderConfig
from nrc_model.eval.frames import select_frames
from nrc_model.eval.metrics import depth_order_accuracy
from nrc_model.eval.protocol import check_protocol, protocol_masks, why_nothing_scored
from nrc_model.eval.results import result_identity
from nrc_model.model import NRC


@torch.no_grad()
def depth_map(model: NRC, frame: Frame, stride: int = 4, chunk: int = 4096) -> np.ndarray:
    """(H, W) float32 z-depth (metres) rendered by the decoder from the frame's own view:
    expected termination depth of rays through every ``stride``-th pixel, upsampled. The view's
    pose is its record's, or for a frame without a pose the identity (``own_view_pose``): the
    source and the rendered view are one camera, so the world they share is any."""
    device = next(model.parameters()).device
    h, w = frame.rgb.shape[:2]
    if stride > min(h, w):
        raise ConfigError("stride", f"{stride} is larger than frame {frame.key} ({w} x {h} px); at most {min(h, w)}")
    K = np.array(frame.record["K"], np.float64)
    pose = own_view_pose(frame.record)
    vv, uu = np.mgrid[stride // 2:h:stride, stride // 2:w:stride]
    origins, dirs = pixel_rays(K, pose, uu.ravel(), vv.ravel())
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=device)
    batch = {"src": t(frame.rgb.transpose(2, 0, 1) / 255.0)[None], "K_src": t(K)[None], "src_cam2world": t(pose)[None]}
    features = model.encode(batch["src"])
    depths = []
    for i in range(0, len(dirs), chunk):
        result = model.render_rays(features, batch, t(origins[i:i + chunk])[None], t(dirs[i:i + chunk])[None])
        depths.append(result.get("fine_depth", result["coarse_depth"])[0].cpu().numpy())
    along = np.concatenate(depths)
    z = along * (dirs @ pose[:3, 2])  # distance along the unit ray -> z-depth
    small = z.reshape(vv.shape).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def object_depths(frame: Frame, segments: np.ndarray, pred_depth: np.ndarray, protocol: str,
                  min_pixels: int = 20) -> list[tuple[float, float]]:
    """(ground truth, predicted) depth per object of a frame, by the paper's protocol: truth is
    the mean depth over the object's mask, the prediction the mean predicted depth over the
    segment with the largest IoU with that mask. Walls, floors and ceilings are not objects."""
    _, objects = protocol_masks(frame, protocol)  # objects: not walls, floors or ceilings
    out = []
    seg_ids = np.unique(segments)
    for obj in np.unique(frame.inst[objects]):
        mask = (frame.inst == obj) & (frame.depth > 0)
        if mask.sum() < min_pixels:
            continue
        ious = [((segments == s) & mask).sum() / ((segments == s) | mask).sum() for s in seg_ids]
        best = segments == seg_ids[int(np.argmax(ious))]
        out.append((float(frame.depth[mask].mean()), float(pred_depth[best].mean())))
    return out


def depth_order(cfg: DepthOrderConfig, progress: Callable[[int, int], None] | None = None) -> dict:
    """Depth-ordering accuracy over object pairs; NRC's segments and a k-means baseline, both
    with NRC's rendered depth. Writes OUT (JSON)."""
    check_protocol(cfg.protocol)
    check_file_target(Path(cfg.out))  # not after the whole evaluation
    model = load_model(cfg.checkpoint, cfg.device)
    frames_root = Path(cfg.frames)
    rows = select_frames(frames_root, cfg.split_from, cfg.split, cfg.max_frames)
    k = model.codebook.active_codes()
    candidates, scored, objects = {"nrc": [], "kmeans_rgb": []}, 0, 0
    class_names: dict[int, str] = {}
    for frame, codes in frames_with_codes(model, frames_root, rows, (), progress):
        if frame.depth is None or frame.inst is None:  # no truth to order objects by
            continue
        scored += 1
        class_names.update({int(v["class_id"]): v["class_name"] for v in frame.record["instances"].values()})
        pred = depth_map(model, frame, cfg.stride)
        for name, segments in (("nrc", codes), ("kmeans_rgb", kmeans_labels(frame, k, False, cfg.seed))):
            objs = object_depths(frame, segments, pred, cfg.protocol)
            objects += len(objs) if name == "nrc" else 0
            for i in range(len(objs)):
                for j in range(i + 1, len(objs)):
                    if objs[i][0] != objs[j][0]:
                        candidates[name].append((objs[i][0] < objs[j][0], objs[i][1], objs[j][1]))
    rng = np.random.default_rng(cfg.seed)
    result = {"protocol": cfg.protocol, "frames": len(rows), "scored_frames": scored, "checkpoint": str(cfg.checkpoint),
              "identity": result_identity(cfg)}
    if scored and not candidates["nrc"]:  # frames with truth, and no pair to order: say why
        result["nothing_scored"] = (why_nothing_scored(cfg.protocol, class_names) if not objects else
                                    "no frame holds two objects (not walls, floors or ceilings; 20 pixels or more) "
                                    "at different depths")
    for name, cands in candidates.items():
        picked = [cands[i] for i in rng.permutation(len(cands))[:cfg.pairs]]
        acc = depth_order_accuracy([p[0] for p in picked], [p[1] for p in picked], [p[2] for p in picked])
        ties = sum(p[1] == p[2] for p in picked)
        entry = {"accuracy": None if acc != acc else acc, "n_pairs": len(picked), "ties": ties}
        if name == "nrc":
            result.update(entry)
        else:
            result["baseline"] = {"name": "kmeans_rgb segments with NRC depth", **entry}
    write_json_atomic(Path(cfg.out), result)
    return result

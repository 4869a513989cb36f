"""Evaluation of a trained NRC on frames: unsupervised segmentation (ARI, FG-ARI, against
colour-clustering baselines), depth maps from the decoder, depth ordering, the codebook made
visible, training curves, and frozen features for downstream use."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from nrc_data.camera import pixel_rays
from nrc_data.fileio import atomic_path, sha256_file, write_bytes_atomic, write_json_atomic
from nrc_data.frames import DatasetError, FrameReader, decode_png16, decode_rgb, load_index, load_manifest

from .config import ModelConfig
from .metrics import BACKGROUND_CLASSES, adjusted_rand_index, depth_order_accuracy, foreground_ari
from .model import NRC
from .train import load_checkpoint, state_dict_error

# The paper's protocol: the 20 largest THOR categories it lists, and the ceiling. Wall, Sofa,
# ShelvingUnit, FloorLamp and HousePlant are not in its list.
PAPER_CLASSES = ("ArmChair", "Bathtub", "BathtubBasin", "Bed", "Cabinet", "Drawer", "Dresser", "Chair",
                 "CounterTop", "Curtains", "Desk", "Desktop", "CoffeeTable", "DiningTable", "SideTable", "Floor",
                 "Fridge", "Television", "TVStand", "Toilet", "Ceiling")
PROTOCOLS = ("paper", "all")


# --- inputs ----------------------------------------------------------------------------------------

def load_model(checkpoint: Path, device: str = "cpu") -> NRC:
    """The model of a checkpoint, in eval mode; ValueError naming the file if it does not fit."""
    state = load_checkpoint(Path(checkpoint))
    try:
        model = NRC(ModelConfig.from_dict(state["model_config"]))
        model.load_state_dict(state["model"])
    except (ValueError, RuntimeError, TypeError) as e:
        raise ValueError(f"{checkpoint}: does not fit its model config ({state_dict_error(e)})") from None
    if device not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device here")
    return model.to(device).eval()


@dataclass
class Frame:
    key: str
    rgb: np.ndarray  # (H, W, 3) uint8
    inst: np.ndarray | None  # (H, W) uint16
    depth: np.ndarray | None  # (H, W) float32 metres, 0 = none
    record: dict


def select_frames(frames: Path, split_from: Path | None = None, split: str = "test",
                  max_frames: int | None = None) -> list[dict]:
    """Index rows of the frames to evaluate: those of ``split``'s scenes when ``split_from``
    names a pair dataset made from ``frames``; at most ``max_frames``, evenly spaced."""
    frames = Path(frames)
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames must be at least 1, got {max_frames}")
    manifest = load_manifest(frames, kind="frames")
    rows = load_index(frames, manifest).to_pylist()
    if split_from is not None:
        pairs = load_manifest(Path(split_from), kind="pairs")
        if pairs["source"]["manifest_sha256"] != sha256_file(frames / "manifest.json"):
            raise DatasetError(f"{split_from}: its pairs were made from another frame dataset than {frames}")
        if split not in pairs["splits"]:
            raise DatasetError(f"{split_from}: no split {split!r} (splits: {', '.join(pairs['splits'])})")
        scenes = set(pairs["splits"][split])
        rows = [r for r in rows if r["scene"] in scenes]
    if not rows:
        raise DatasetError(f"{frames}: no frames to evaluate" + (f" in split {split!r}" if split_from else ""))
    if max_frames is not None and len(rows) > max_frames:
        rows = [rows[i] for i in np.linspace(0, len(rows) - 1, max_frames).round().astype(int)]
    return rows


def read_frames(root: Path, rows: list[dict], need: tuple[str, ...] = ()) -> list[Frame]:
    out = []
    with FrameReader(Path(root)) as reader:
        for row in rows:
            for field in need:
                if row[f"{field}_offset"] is None:
                    what = {"depth": "depth maps", "inst": "instance maps"}[field]
                    raise DatasetError(f"{root}: frame {row['key']} has no {field} field; this command needs {what}")
            record = json.loads(reader.read(row, "json"))
            inst = decode_png16(reader.read(row, "inst")) if row["inst_offset"] is not None else None
            depth = None
            if row["depth_offset"] is not None:
                depth = decode_png16(reader.read(row, "depth")).astype(np.float32) * record["depth_scale"]
            out.append(Frame(row["key"], decode_rgb(reader.read(row, "rgb")), inst, depth, record))
    return out


# --- segmentation -----------------------------------------------------------------------------------

@torch.no_grad()
def code_maps(model: NRC, frames: list[Frame], batch: int = 16) -> list[np.ndarray]:
    """(H, W) uint16 nearest-active-code index per pixel for each frame (feature cells
    upsampled to the image, nearest)."""
    device = next(model.parameters()).device
    out = []
    for i in range(0, len(frames), batch):
        chunk = frames[i:i + batch]
        images = torch.from_numpy(np.stack([f.rgb for f in chunk])).permute(0, 3, 1, 2).float().div(255).to(device)
        features = model.encode(images)  # (B, D, h, w)
        codes = model.codebook.nearest(features.permute(0, 2, 3, 1)).cpu().numpy().astype(np.uint16)
        for frame, c in zip(chunk, codes):
            h, w = frame.rgb.shape[:2]
            out.append(cv2.resize(c, (w, h), interpolation=cv2.INTER_NEAREST))
    return out


def frames_with_codes(model: NRC, root: Path, rows: list[dict], need: tuple[str, ...] = (),
                      progress: Callable[[int, int], None] | None = None, chunk: int = 16):
    """(frame, code map) for each row, reading and encoding ``chunk`` frames at a time."""
    for start in range(0, len(rows), chunk):
        frames = read_frames(root, rows[start:start + chunk], need=need)
        yield from zip(frames, code_maps(model, frames))
        if progress:
            progress(min(start + chunk, len(rows)), len(rows))


def protocol_masks(frame: Frame, protocol: str) -> tuple[np.ndarray, np.ndarray]:
    """(evaluated pixels, foreground pixels) (H, W) bool for a frame under a protocol."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    classes = {int(k): v["class_name"] for k, v in frame.record["instances"].items()}
    ids = np.unique(frame.inst)
    keep = {int(i) for i in ids if i and (protocol == "all" or classes.get(int(i)) in PAPER_CLASSES)}
    fg = {int(i) for i in keep if classes.get(int(i)) not in BACKGROUND_CLASSES}
    return np.isin(frame.inst, list(keep)), np.isin(frame.inst, list(fg))


def kmeans_labels(frame: Frame, k: int, with_position: bool, seed: int = 0) -> np.ndarray:
    """(H, W) k-means clusters of pixel colour (optionally with position), OpenCV's k-means++."""
    h, w = frame.rgb.shape[:2]
    x = frame.rgb.reshape(-1, 3).astype(np.float32) / 255.0
    if with_position:
        vv, uu = np.mgrid[0:h, 0:w]
        x = np.concatenate([x, np.stack([uu.ravel() / w, vv.ravel() / h], 1).astype(np.float32)], 1)
    cv2.setRNGSeed(seed)
    k = max(1, min(k, len(np.unique(x, axis=0))))
    _, labels, _ = cv2.kmeans(x, k, None, (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3), 1,
                              cv2.KMEANS_PP_CENTERS)
    return labels.reshape(h, w)


BASELINES: dict[str, Callable[[Frame, int, np.random.Generator], np.ndarray]] = {
    "kmeans_rgb": lambda f, k, rng: kmeans_labels(f, k, with_position=False),
    "kmeans_rgb_xy": lambda f, k, rng: kmeans_labels(f, k, with_position=True),
    "random": lambda f, k, rng: rng.integers(0, max(k, 1), f.rgb.shape[:2]),
}


def score_frame(frame: Frame, labels: np.ndarray, protocol: str) -> dict:
    evaluated, fg = protocol_masks(frame, protocol)
    ari = adjusted_rand_index(frame.inst[evaluated], labels[evaluated]) if evaluated.any() else float("nan")
    return {"ari": ari, "fg_ari": foreground_ari(frame.inst, labels, fg)}


def _mean(values) -> float | None:
    v = np.array([x for x in values if x == x], float)
    return float(v.mean()) if len(v) else None


def colourise(labels: np.ndarray) -> np.ndarray:
    """(H, W) labels -> (H, W, 3) uint8, a stable colour per label."""
    lab = labels.astype(np.int64)
    h = (lab * 2654435761) & 0xFFFFFF
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], -1).astype(np.uint8)
    rgb[lab == 0] = rgb[lab == 0] // 3  # keep label 0 dark but visible
    return rgb


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image[..., ::-1] if image.ndim == 3 else image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def segment(checkpoint: Path, frames_root: Path, out: Path, split_from: Path | None = None, split: str = "test",
            protocol: str = "paper", max_frames: int | None = None, seed: int = 0, device: str = "cpu",
            progress: Callable[[int, int], None] | None = None) -> dict:
    """Segment frames with the codebook; write masks, side-by-side images and metrics.json."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    model = load_model(checkpoint, device)
    rows = select_frames(frames_root, split_from, split, max_frames)
    k = model.codebook.active_codes()
    rng = np.random.default_rng(seed)
    per_frame, baseline_scores = [], {name: [] for name in BASELINES}
    out = Path(out)
    for frame, codes in frames_with_codes(model, frames_root, rows, ("inst",), progress):
        scores = score_frame(frame, codes, protocol)
        per_frame.append({"key": frame.key, **scores})
        for name, make in BASELINES.items():
            baseline_scores[name].append(score_frame(frame, make(frame, k, rng), protocol))
        write_bytes_atomic(out / "masks" / f"{frame.key}.png", _png(codes))
        vis = np.concatenate([frame.rgb, colourise(frame.inst), colourise(codes.astype(np.int64) + 1)], 1)
        write_bytes_atomic(out / "vis" / f"{frame.key}.png", _png(vis))
    metrics = {
        "protocol": protocol, "checkpoint": str(checkpoint), "frames": len(per_frame), "active_codes": k,
        "ari": _mean(r["ari"] for r in per_frame), "fg_ari": _mean(r["fg_ari"] for r in per_frame),
        "per_frame": [{k_: (None if v != v else v) if isinstance(v, float) else v for k_, v in r.items()} for r in per_frame],
        "baselines": {name: {"ari": _mean(s["ari"] for s in scores), "fg_ari": _mean(s["fg_ari"] for s in scores)}
                      for name, scores in baseline_scores.items()},
    }
    write_json_atomic(out / "metrics.json", metrics)
    return metrics


# --- depth ----------------------------------------------------------------------------------------

@torch.no_grad()
def depth_map(model: NRC, frame: Frame, stride: int = 4, chunk: int = 4096) -> np.ndarray:
    """(H, W) float32 z-depth (metres) rendered by the decoder from the frame's own view:
    expected termination depth of rays through every ``stride``-th pixel, upsampled."""
    device = next(model.parameters()).device
    h, w = frame.rgb.shape[:2]
    K = np.array(frame.record["K"], np.float64)
    pose = np.array(frame.record["cam2world"], np.float64)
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


def depth_order(checkpoint: Path, frames_root: Path, out: Path, split_from: Path | None = None, split: str = "test",
                pairs: int = 2000, protocol: str = "paper", max_frames: int | None = None, stride: int = 4,
                seed: int = 0, device: str = "cpu", progress: Callable[[int, int], None] | None = None) -> dict:
    """Depth-ordering accuracy over object pairs; NRC's segments and a k-means baseline, both
    with NRC's rendered depth. Writes ``out`` (JSON)."""
    if pairs < 1:
        raise ValueError(f"--pairs must be at least 1, got {pairs}")
    if stride < 1:
        raise ValueError(f"--stride must be at least 1, got {stride}")
    model = load_model(checkpoint, device)
    rows = select_frames(frames_root, split_from, split, max_frames)
    k = model.codebook.active_codes()
    candidates = {"nrc": [], "kmeans_rgb": []}
    for frame, codes in frames_with_codes(model, frames_root, rows, ("depth", "inst"), progress):
        pred = depth_map(model, frame, stride)
        for name, segments in (("nrc", codes), ("kmeans_rgb", kmeans_labels(frame, k, False, seed))):
            objs = object_depths(frame, segments, pred, protocol)
            for i in range(len(objs)):
                for j in range(i + 1, len(objs)):
                    if objs[i][0] != objs[j][0]:
                        candidates[name].append((objs[i][0] < objs[j][0], objs[i][1], objs[j][1]))
    rng = np.random.default_rng(seed)
    result = {"protocol": protocol, "frames": len(rows), "checkpoint": str(checkpoint)}
    for name, cands in candidates.items():
        picked = [cands[i] for i in rng.permutation(len(cands))[:pairs]]
        acc = depth_order_accuracy([p[0] for p in picked], [p[1] for p in picked], [p[2] for p in picked])
        ties = sum(p[1] == p[2] for p in picked)
        entry = {"accuracy": None if acc != acc else acc, "n_pairs": len(picked), "ties": ties}
        if name == "nrc":
            result.update(entry)
        else:
            result["baseline"] = {"name": "kmeans_rgb segments with NRC depth", **entry}
    write_json_atomic(Path(out), result)
    return result


# --- the codebook made visible, training curves ---------------------------------------------------

def codebook_sheet(checkpoint: Path, frames_root: Path, out: Path, split_from: Path | None = None,
                   split: str = "test", max_frames: int | None = 64, crops: int = 8, crop: int = 32,
                   tile: int = 48, device: str = "cpu") -> Path:
    """A PNG with one row per active code: crops of the largest regions assigned to it, from
    different frames (the paper's Figure 1)."""
    model = load_model(checkpoint, device)
    rows = select_frames(frames_root, split_from, split, max_frames)
    frames = read_frames(frames_root, rows)
    maps = code_maps(model, frames)
    k = model.codebook.active_codes()
    found: dict[int, list[tuple[int, int, float, float]]] = {c: [] for c in range(k)}  # area, frame, cx, cy
    for i, codes in enumerate(maps):
        for c in np.unique(codes):
            n, labels, stats, centroids = cv2.connectedComponentsWithStats((codes == c).astype(np.uint8))
            if n > 1:
                j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
                found[int(c)].append((int(stats[j, cv2.CC_STAT_AREA]), i, *centroids[j]))
    label_w = 70
    sheet = np.full((k * (tile + 4) + 4, label_w + crops * (tile + 4), 3), 255, np.uint8)
    for c in range(k):
        y = 4 + c * (tile + 4)
        share = sum(int((m == c).sum()) for m in maps) / max(1, sum(m.size for m in maps))
        cv2.putText(sheet, f"code {c}", (4, y + tile // 2), cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(sheet, f"{100 * share:.1f}%", (4, y + tile // 2 + 14), cv2.FONT_HERSHEY_PLAIN, 0.8, (90, 90, 90), 1, cv2.LINE_AA)
        for n, (_, i, cx, cy) in enumerate(sorted(found[c], reverse=True)[:crops]):
            img = frames[i].rgb
            h, w = img.shape[:2]
            x0 = int(np.clip(cx - crop / 2, 0, max(0, w - crop)))
            y0 = int(np.clip(cy - crop / 2, 0, max(0, h - crop)))
            patch = cv2.resize(img[y0:y0 + crop, x0:x0 + crop], (tile, tile), interpolation=cv2.INTER_NEAREST)
            x = label_w + n * (tile + 4)
            sheet[y:y + tile, x:x + tile] = patch
    write_bytes_atomic(Path(out), _png(sheet))
    return Path(out)


def curves(run: Path, out: Path | None = None) -> Path:
    """RUN/curves.png: loss, PSNR and active codes over steps, from RUN/metrics.jsonl."""
    run = Path(run)
    path = run / "metrics.jsonl"
    if not path.is_file():
        raise DatasetError(f"{path}: missing; is {run} a run directory of nrc-model train?")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if not rows:
        raise DatasetError(f"{path}: no rows yet")
    steps = np.array([r["step"] for r in rows], float)
    panel_w, panel_h, pad = 360, 180, 30
    sheet = np.full((3 * panel_h, panel_w, 3), 255, np.uint8)
    for p, name in enumerate(("loss", "psnr", "active_codes")):
        values = np.array([r[name] for r in rows], float)
        top = p * panel_h
        lo, hi = float(values.min()), float(values.max())
        span = hi - lo or 1.0
        x = pad + (steps - steps.min()) / max(1.0, steps.max() - steps.min()) * (panel_w - 2 * pad)
        y = top + panel_h - pad - (values - lo) / span * (panel_h - 2 * pad)
        cv2.rectangle(sheet, (pad, top + pad), (panel_w - pad, top + panel_h - pad), (200, 200, 200), 1)
        cv2.polylines(sheet, [np.stack([x, y], 1).astype(np.int32)], False, (235, 190, 170), 1, cv2.LINE_AA)
        smooth = np.convolve(y - top, np.ones(min(25, len(y))) / min(25, len(y)), mode="valid") + top  # a moving mean
        xs = x[len(x) - len(smooth):] if len(smooth) else x
        cv2.polylines(sheet, [np.stack([xs, smooth], 1).astype(np.int32)], False, (200, 60, 30), 2, cv2.LINE_AA)
        cv2.putText(sheet, f"{name}  {lo:.4g} .. {hi:.4g}   steps {int(steps.min())}..{int(steps.max())}",
                    (pad, top + pad - 8), cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1, cv2.LINE_AA)
    out = Path(out) if out else run / "curves.png"
    write_bytes_atomic(out, _png(sheet))
    return out


# --- frozen features --------------------------------------------------------------------------------

@torch.no_grad()
def export_features(checkpoint: Path, frames_root: Path, out: Path, split_from: Path | None = None,
                    split: str = "test", max_frames: int | None = None, grid: int = 8, device: str = "cpu",
                    progress: Callable[[int, int], None] | None = None) -> dict:
    """Per frame: the categorical code of every feature cell and the instance codes average-
    pooled to a ``grid`` x ``grid`` map, in OUT/features.parquet; OUT/meta.json says what."""
    if grid < 1:
        raise ValueError(f"--grid must be at least 1, got {grid}")
    model = load_model(checkpoint, device)
    rows = select_frames(frames_root, split_from, split, max_frames)
    schema = pa.schema([("key", pa.string()), ("scene", pa.int32()), ("video", pa.int16()), ("t", pa.int32()),
                        ("codes", pa.list_(pa.uint16())), ("instance", pa.list_(pa.float16()))])
    out = Path(out)
    shape = None
    with atomic_path(out / "features.parquet") as tmp:
        with pq.ParquetWriter(tmp, schema) as writer:
            for start in range(0, len(rows), 16):
                chunk = rows[start:start + 16]
                frames = read_frames(frames_root, chunk)
                images = torch.from_numpy(np.stack([f.rgb for f in frames])).permute(0, 3, 1, 2).float().div(255).to(device)
                f = model.encode(images)  # (B, D, h, w)
                B, D, h, w = f.shape
                cells = f.permute(0, 2, 3, 1).reshape(B, h * w, D)
                codes = model.codebook.nearest(cells)  # (B, h*w)
                instance = model.variation(model.codebook.codes[codes], cells)  # (B, h*w, D)
                pooled = torch.nn.functional.adaptive_avg_pool2d(instance.reshape(B, h, w, D).permute(0, 3, 1, 2), grid)
                pooled = pooled.permute(0, 2, 3, 1).reshape(B, -1).cpu().numpy().astype(np.float16)
                shape = {"codes": [h, w], "instance": [grid, grid, D]}
                writer.write_table(pa.table({
                    "key": [r["key"] for r in chunk], "scene": [r["scene"] for r in chunk],
                    "video": [r["video"] for r in chunk], "t": [r["t"] for r in chunk],
                    "codes": [c.tolist() for c in codes.cpu().numpy().astype(np.uint16)],
                    "instance": [p for p in pooled],
                }, schema=schema))
                if progress:
                    progress(min(start + 16, len(rows)), len(rows))
    meta = {"kind": "features", "checkpoint": str(checkpoint), "checkpoint_sha256": sha256_file(Path(checkpoint)),
            "frames": len(rows), "shapes": shape,
            "columns": {"codes": "categorical code per feature cell (H/2 x W/2, row-major), uint16",
                        "instance": "instance codes l + eps G([l, f]) average-pooled to grid x grid x D, row-major, float16"}}
    write_json_atomic(out / "meta.json", meta)
    return meta

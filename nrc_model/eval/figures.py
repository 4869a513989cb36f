"""Figures: the codebook made visible (a row of crops per code, from different scenes), the
same for segmentation's most used codes labelled with their majority class
(``categories.png``), label maps in colour, and training curves."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from nrc_data.contract.codecs import check_image_name, encode_image_as
from nrc_data.run.fileio import check_file_target, write_bytes_atomic
from nrc_model.eval.codes import frames_with_codes, load_model
from nrc_model.eval.configs import SheetConfig
from nrc_model.eval.frames import select_frames
from nrc_model.run_dir import read_metrics

FONT = cv2.FONT_HERSHEY_PLAIN


def colourise(labels: np.ndarray) -> np.ndarray:
    """(H, W) labels -> (H, W, 3) uint8, a stable colour per label."""
    lab = labels.astype(np.int64)
    h = (lab * 2654435761) & 0xFFFFFF
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], -1).astype(np.uint8)
    rgb[lab == 0] = rgb[lab == 0] // 3  # keep label 0 dark but visible
    return rgb


def png(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) RGB or (H, W) image."""
    ok, buf = cv2.imencode(".png", image[..., ::-1] if image.ndim == 3 else image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


MASKED = (128, 128, 128)  # a crop's pixels outside the code's region, and the padding around it


class CodeCrops:
    """For each code, crops (tile, tile, 3) of the largest region it covers in a frame, its
    own pixels alone: the region's bounding box, the pixels outside the region grey, scaled to
    fit the tile (so a background region shows the background, not the object it surrounds,
    and a region of a 1600 px image is no speck). Collected as frames stream by: the largest
    regions of different scenes first (round robin over scenes), at most ``per_code`` kept per
    code."""

    def __init__(self, per_code: int = 8, tile: int = 48):
        self.per_code, self.tile = per_code, tile
        self._found: dict[int, list[tuple[int, int, np.ndarray]]] = {}  # code -> (area, scene, crop)

    def add(self, rgb: np.ndarray, codes: np.ndarray, scene: int) -> None:
        """Offer the regions of a frame: image (H, W, 3) uint8, code map (H, W)."""
        for c in np.unique(codes):
            n, regions, stats, _ = cv2.connectedComponentsWithStats((codes == c).astype(np.uint8))
            if n > 1:
                j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
                pool = self._found.setdefault(int(c), [])
                pool.append((int(stats[j, cv2.CC_STAT_AREA]), scene, self._cut(rgb, regions, j, stats[j])))
                self._found[int(c)] = self._ranked(pool)[:self.per_code]

    def _cut(self, rgb: np.ndarray, regions: np.ndarray, j: int, stat: np.ndarray) -> np.ndarray:
        """Region ``j`` of ``regions`` (H, W) labels, its bounding box ``stat`` (x, y, w, h, ...)."""
        x, y, w, h = (int(v) for v in stat[:4])
        patch = rgb[y:y + h, x:x + w].copy()
        patch[regions[y:y + h, x:x + w] != j] = MASKED
        scale = self.tile / max(w, h)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        patch = cv2.resize(patch, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST)
        tile = np.full((self.tile, self.tile, 3), MASKED, np.uint8)
        top, left = (self.tile - size[1]) // 2, (self.tile - size[0]) // 2
        tile[top:top + size[1], left:left + size[0]] = patch
        return tile

    @staticmethod
    def _ranked(pool: list) -> list:
        """Largest first within each scene, then by (rank in its scene, -area): one crop from
        every scene before a second from any."""
        rank: dict[int, int] = {}
        keyed = []
        for area, scene, patch in sorted(pool, key=lambda p: -p[0]):
            keyed.append(((rank.get(scene, 0), -area), (area, scene, patch)))
            rank[scene] = rank.get(scene, 0) + 1
        return [p for _, p in sorted(keyed, key=lambda kp: kp[0])]

    def crops(self, code: int) -> list[np.ndarray]:
        return [patch for _, _, patch in self._found.get(code, [])]

    def scenes(self, code: int) -> int:
        """How many scenes the kept crops of ``code`` come from."""
        return len({scene for _, scene, _ in self._found.get(code, [])})


def code_sheet(rows: list[tuple[list[str], list[np.ndarray]]], crops: int, tile: int) -> np.ndarray:
    """(H, W, 3) uint8 sheet: one row per (text lines, crops (tile, tile, 3)), the text at
    the left, the crops beside it."""
    lines = [line for text, _ in rows for line in text]
    label_w = 8 + max([cv2.getTextSize(line, FONT, 0.9, 1)[0][0] for line in lines] or [60])
    sheet = np.full((max(1, len(rows)) * (tile + 4) + 4, label_w + crops * (tile + 4), 3), 255, np.uint8)
    for r, (text, patches) in enumerate(rows):
        y = 4 + r * (tile + 4)
        for i, line in enumerate(text):
            colour = (0, 0, 0) if i == 0 else (90, 90, 90)
            cv2.putText(sheet, line, (4, y + 12 + 13 * i), FONT, 0.9 if i == 0 else 0.8, colour, 1, cv2.LINE_AA)
        for n, patch in enumerate(patches[:crops]):
            x = label_w + n * (tile + 4)
            sheet[y:y + tile, x:x + tile] = patch
    return sheet


def codebook_sheet(cfg: SheetConfig) -> Path:
    """An image (PNG or JPEG, as OUT's extension says) with one row per active code: crops
    of the largest regions assigned to it, from different scenes first, and the code's share of
    the pixels (the paper's Figure 1)."""
    out = check_image_name(cfg.out)
    check_file_target(out)  # not after the whole sheet
    model = load_model(cfg.checkpoint, cfg.device)
    frames_root, crops, tile = Path(cfg.frames), cfg.crops, cfg.tile
    rows = select_frames(frames_root, cfg.split_from, cfg.split, cfg.max_frames)
    k = model.codebook.active_codes()
    picker = CodeCrops(crops, tile)
    pixels = np.zeros(k, np.int64)
    for frame, codes in frames_with_codes(model, frames_root, rows):
        picker.add(frame.rgb, codes, frame.record["scene"])
        pixels += np.bincount(codes.ravel(), minlength=k)[:k]
    share = pixels / max(1, pixels.sum())
    sheet = code_sheet([([f"code {c}", f"{100 * share[c]:.1f}%"], picker.crops(c)) for c in range(k)], crops, tile)
    write_bytes_atomic(out, encode_image_as(out, sheet))
    return out


def categories_sheet(picker: CodeCrops, codes: list[dict], top: int = 16) -> np.ndarray:
    """The ``top`` most used codes (``codes``: rows of segment's code table, most used first),
    each with its crops, its majority class and purity (or "no labels", where the frames have
    no instance maps), its share of the pixels."""
    def text(c: dict) -> list[str]:
        share = f"share {100 * c['share']:.1f}%"
        if c["majority_class_name"] is None:
            head, figures = f"code {c['code']}: no labels", share
        else:
            head, figures = f"code {c['code']}: {c['majority_class_name']}", f"purity {100 * c['purity']:.0f}%  {share}"
        return [head, figures, _count(picker.scenes(c["code"]), "scene") + " shown"]

    return code_sheet([(text(c), picker.crops(c["code"])) for c in codes[:top]], picker.per_code, picker.tile)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


CURVES = ("step", "loss", "psnr", "active_codes")  # what curves reads of each metrics row


def plot_panels(panels: list[tuple[str, list, list, dict[str, float]]], smooth: int = 1,
                panel_w: int = 360, panel_h: int = 180, pad: int = 30) -> np.ndarray:
    """(H, W, 3) uint8: one panel per (title, steps, values, references) stacked: the values
    over the steps (with a moving mean of ``smooth`` points over them) and each reference (a
    name and a value, e.g. a baseline's score) as a dashed level."""
    sheet = np.full((len(panels) * panel_h, panel_w, 3), 255, np.uint8)
    for p, (title, steps, values, references) in enumerate(panels):
        steps, values = np.asarray(steps, float), np.asarray(values, float)
        top = p * panel_h
        levels = np.concatenate([values, list(references.values())])
        lo, hi = float(levels.min()), float(levels.max())
        span = hi - lo or 1.0
        x = pad + (steps - steps.min()) / max(1.0, steps.max() - steps.min()) * (panel_w - 2 * pad)
        level_y = lambda v: top + panel_h - pad - (v - lo) / span * (panel_h - 2 * pad)
        y = level_y(values)
        cv2.rectangle(sheet, (pad, top + pad), (panel_w - pad, top + panel_h - pad), (200, 200, 200), 1)
        for name, value in references.items():
            for x0 in range(pad, panel_w - pad, 8):
                cv2.line(sheet, (x0, int(level_y(value))), (min(x0 + 4, panel_w - pad), int(level_y(value))), (90, 140, 90), 1)
            label = f"{name} {value:.3g}"
            (w, _), _ = cv2.getTextSize(label, FONT, 0.7, 1)
            cv2.putText(sheet, label, (panel_w - pad - w - 2, int(level_y(value)) + 12), FONT, 0.7, (90, 140, 90), 1,
                        cv2.LINE_AA)
        cv2.polylines(sheet, [np.stack([x, y], 1).astype(np.int32)], False, (235, 190, 170), 1, cv2.LINE_AA)
        if smooth > 1:
            n = min(smooth, len(y))
            mean = np.convolve(y - top, np.ones(n) / n, mode="valid") + top
            cv2.polylines(sheet, [np.stack([x[len(x) - len(mean):], mean], 1).astype(np.int32)], False, (200, 60, 30),
                          2, cv2.LINE_AA)
        else:
            for xi, yi in zip(x, y):
                cv2.circle(sheet, (int(xi), int(yi)), 3, (200, 60, 30), -1, cv2.LINE_AA)
        cv2.putText(sheet, f"{title}  {values.min():.4g} .. {values.max():.4g}   steps {int(steps.min())}..{int(steps.max())}",
                    (pad, top + pad - 8), FONT, 0.9, (0, 0, 0), 1, cv2.LINE_AA)
    return sheet


def curves(run: Path, out: Path | None = None) -> Path:
    """RUN/curves.png: loss, PSNR, active codes and the score s over steps, from
    RUN/metrics.jsonl (s only where the run logged it)."""
    run = Path(run)
    rows = read_metrics(run, CURVES)
    names = list(CURVES[1:]) + (["score"] if all("score" in r for r in rows) else [])  # older runs did not log s
    steps = [r["step"] for r in rows]
    sheet = plot_panels([(name, steps, [r[name] for r in rows], {}) for name in names], smooth=25)
    out = Path(out) if out else run / "curves.png"
    write_bytes_atomic(out, png(sheet))
    return out

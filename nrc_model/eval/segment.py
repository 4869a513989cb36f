"""Unsupervised segmentation, scored as the paper reads it and across scenes.

Every method (NRC's codes and each baseline) labels every pixel of every evaluated frame.
Per frame: ARI and FG-ARI against instance ids and against class ids, and the paper's reading
("segmentations at both the class and instance level are correct"): per frame the larger of
the two. Across frames: NMI and purity of the labels against class ids over the scored pixels
of all frames pooled, from contingency tables accumulated as the frames stream by. Frames
without an instance map (an import without labels) get masks and visualisations but no
scores; where none has one, nothing is scored and the result says so, as it says why where
the protocol keeps no pixel of the frames' classes.

Mask-only data (every labelled frame holds one instance, a foreground mask: DTU's) has no
instances to tell apart: an ARI over one instance is 0 for every labeling. Its frames are
scored foreground against background instead (``truth`` "mask"): per frame the best IoU of
one segment with the foreground and with the background, and the ARI of the labels against
the two over every pixel; pooled, the NMI of labels against foreground and background.

An output folder holds one run: it is written whole, into an empty folder or over an older
segment output (marked by ``.nrc-segment``, which lists its files: those go first), under the
output lock.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable

import numpy as np

from nrc_data.run.claim import replace_marked_output
from nrc_data.run.fileio import write_bytes_atomic, write_json_atomic
from nrc_data.run.lock import output_lock
from nrc_model.eval.baselines import PER_FRAME_BASELINES, GlobalColourKMeans
from nrc_model.eval.codes import frames_with_codes, load_model
from nrc_model.eval.configs import SegmentConfig
from nrc_model.eval.figures import CodeCrops, categories_sheet, colourise, png
from nrc_model.eval.frames import mask_only, read_images, select_frames
from nrc_model.eval.metrics import Contingency, best_iou, masked_ari, normalized_mutual_info, purity
from nrc_model.eval.protocol import Truth, check_protocol, frame_truth, mask_truth, why_nothing_scored
from nrc_model.eval.results import MARKER, METRICS, Metric, result_identity, segment_metrics

GLOBAL_KMEANS = "kmeans_global_rgb"
LAST = "metrics.json"  # written last: its presence means the output is complete
CLASSES, SHEET = "classes.json", "categories.png"  # what the codes hold, written after the frames


def frame_files(key: str) -> tuple[str, str]:
    """A frame's mask and visualisation in a segment output."""
    return f"masks/{key}.png", f"vis/{key}.png"


def region_iou(region: np.ndarray, labels: np.ndarray, pixels: np.ndarray) -> float:
    """The best IoU of one label's pixels with ``region`` within ``pixels`` (all (H, W))."""
    return best_iou(region & pixels, labels)


# How each metric of the table (results.METRICS) is measured: per frame, from a frame's labels,
# truth and mask; pooled, from the contingency table of all frames' pixels.
MEASURES: dict[str, Callable] = {"ARI": masked_ari, "IoU": region_iou, "NMI": normalized_mutual_info,
                                 "purity": purity}
EITHER = ("instances", "classes")  # what a truth of "either" compares with, the better taken


def score_frame(truth: Truth, labels: np.ndarray, metrics: tuple[Metric, ...] | None = None) -> dict[str, float]:
    """The per-frame ``metrics`` (None: those of frames with instance maps) of a labeling (H, W)
    of a frame; NaN where no pixel is scored (or, for an IoU, the region is empty)."""
    metrics = metrics or tuple(m for m in segment_metrics(mask=False) if not m.pooled)
    @functools.cache
    def measured(measure: str, against: str, pixels: str) -> float:
        return MEASURES[measure](getattr(truth, against), labels, getattr(truth, pixels))

    return {m.name: max(measured(m.measure, against, m.pixels) for against in EITHER)  # both NaN or neither
            if m.truth == "either" else measured(m.measure, m.truth, m.pixels) for m in metrics}


def _finite_or_none(v: float) -> float | None:
    return None if v != v else float(v)


class MethodScores:
    """One method's scores as frames stream by: per-frame rows, and the pooled (label, class)
    counts of the pixels its pooled metrics read. ``mask``: the frames are mask-only, scored
    foreground against background (the metrics of their table, results.segment_metrics)."""

    def __init__(self, shared_labels: bool, mask: bool = False):
        self.shared_labels = shared_labels  # do labels mean the same in every frame?
        metrics = segment_metrics(mask)
        self.per_frame_metrics = tuple(m for m in metrics if not m.pooled)
        self.pooled_metrics = tuple(m for m in metrics if m.pooled)
        self.per_frame: list[dict] = []
        self.pooled = {pixels: Contingency() for pixels in sorted({m.pixels for m in self.pooled_metrics})}

    def add(self, key: str, truth: Truth, labels: np.ndarray) -> None:
        self.per_frame.append({"key": key, **{k: _finite_or_none(v) for k, v in
                                             score_frame(truth, labels, self.per_frame_metrics).items()}})
        for pixels, counts in self.pooled.items():
            mask = getattr(truth, pixels)
            counts.add(labels[mask], truth.classes[mask])

    def summary(self) -> dict:
        """Means of the per-frame scores (frames without a score left out), pooled scores
        (None without pixels), the per-frame rows; the metrics of frames with instance maps that
        mask-only frames do not measure, None."""
        out = {m.name: None for m in METRICS if m.column}
        for m in self.per_frame_metrics:
            v = [r[m.name] for r in self.per_frame if r[m.name] is not None]
            out[m.name] = float(np.mean(v)) if v else None
        for m in self.pooled_metrics:
            counts = self.pooled[m.pixels]
            out[m.name] = MEASURES[m.measure](counts.table()[2]) if counts.pixels else None
        return {**out, "shared_labels": self.shared_labels, "per_frame": self.per_frame}


def code_table(counts: Contingency, class_names: dict[int, str]) -> list[dict]:
    """Per label, most used first: its pixels, share, majority class and purity (the share of
    its pixels in that class)."""
    labels, classes, table = counts.table()
    total = max(1, int(table.sum()))
    rows = []
    for i in np.argsort(-table.sum(1), kind="stable"):
        n, j = int(table[i].sum()), int(table[i].argmax())
        rows.append({"code": int(labels[i]), "pixels": n, "share": n / total, "majority_class": int(classes[j]),
                     "majority_class_name": class_names.get(int(classes[j]), "?"), "purity": int(table[i, j]) / n})
    return rows


def unlabelled_code_table(pixels: np.ndarray) -> list[dict]:
    """Per code used, most used first, from its pixels (K,) over all frames: share, and no class
    (frames without instance maps)."""
    total = max(1, int(pixels.sum()))
    return [{"code": int(c), "pixels": int(pixels[c]), "share": int(pixels[c]) / total, "majority_class": None,
             "majority_class_name": None, "purity": None}
            for c in np.argsort(-pixels, kind="stable") if pixels[c] > 0]


def class_table(counts: Contingency, class_names: dict[int, str]) -> list[dict]:
    """Per class, largest first: its pixels, share, the code holding most of them, that code's
    share of the class, and the code's purity."""
    labels, classes, table = counts.table()
    total = max(1, int(table.sum()))
    rows = []
    for j in np.argsort(-table.sum(0), kind="stable"):
        n, i = int(table[:, j].sum()), int(table[:, j].argmax())
        rows.append({"class_id": int(classes[j]), "class_name": class_names.get(int(classes[j]), "?"), "pixels": n,
                     "share": n / total, "code": int(labels[i]), "code_share_of_class": int(table[i, j]) / n,
                     "code_purity": int(table[i, j]) / int(table[i].sum())})
    return rows


def segment(cfg: SegmentConfig, progress: Callable[[int, int], None] | None = None) -> dict:
    """Segment frames with the codebook and score NRC and the baselines; write OUT/masks/,
    OUT/vis/, OUT/metrics.json, OUT/classes.json and OUT/categories.png (OUT emptied of an older
    segment output first; DatasetError if it holds anything else); return the metrics."""
    check_protocol(cfg.protocol)
    model = load_model(cfg.checkpoint, cfg.device)
    frames_root, out = Path(cfg.frames), Path(cfg.out)
    rows = select_frames(frames_root, cfg.split_from, cfg.split, cfg.max_frames)
    identity = result_identity(cfg)
    files = [f for row in rows for f in frame_files(row["key"])] + [CLASSES, SHEET, LAST]
    with output_lock(out, "nrc-model segment"):
        replace_marked_output(out, MARKER, "a segment output", files, LAST,
                              {"checkpoint": str(cfg.checkpoint), "frames": str(frames_root), **identity})
        metrics = {"protocol": cfg.protocol, "checkpoint": str(cfg.checkpoint), "identity": identity,
                   **_segment_frames(model, cfg, rows, progress)}
        write_json_atomic(out / LAST, metrics)
    return metrics


def _segment_frames(model, cfg: SegmentConfig, rows: list[dict], progress) -> dict:
    """Label, score and draw every frame of ``rows``: masks/, vis/, classes.json and
    categories.png into OUT; the scores (metrics.json's but for what the caller adds).
    classes.json and categories.png describe NRC's codes on every pixel with an instance (a
    protocol leaves classes out of the scores, e.g. Wall and Sofa, not out of what codes hold).
    Longer than most: one pass over the frames feeds every output."""
    frames_root, out = Path(cfg.frames), Path(cfg.out)
    by_mask = cfg.protocol == "all" and mask_only(frames_root, rows)  # the paper's: its categories, never a mask's
    k = model.codebook.active_codes()
    global_kmeans = GlobalColourKMeans.fit(read_images(frames_root, rows), len(rows), k, cfg.kmeans_samples, cfg.seed)
    baselines = {GLOBAL_KMEANS: lambda f, k, rng: global_kmeans.labels(f.rgb), **PER_FRAME_BASELINES}
    scores = {"nrc": MethodScores(shared_labels=True, mask=by_mask),
              **{name: MethodScores(shared_labels=name == GLOBAL_KMEANS, mask=by_mask) for name in baselines}}
    rng = np.random.default_rng(cfg.seed)
    crops = CodeCrops()
    described = Contingency()  # NRC's codes against classes on every pixel with an instance: what a code holds
    pixels = np.zeros(k, np.int64)  # NRC's codes on every pixel
    class_names: dict[int, str] = {}
    protocol_pixels = 0  # the pixels the protocol keeps, of every scored frame
    for frame, codes in frames_with_codes(model, frames_root, rows, (), progress):
        pixels += np.bincount(codes.ravel(), minlength=k)[:k]
        crops.add(frame.rgb, codes, frame.record["scene"])
        mask, vis = frame_files(frame.key)
        write_bytes_atomic(out / mask, png(codes))
        truth_panel = [] if frame.inst is None else [colourise(frame.inst)]
        panels = [frame.rgb, *truth_panel, colourise(codes.astype(np.int64) + 1)]
        write_bytes_atomic(out / vis, png(np.concatenate(panels, 1)))
        if frame.inst is None:  # no labels: drawn, not scored
            continue
        truth = mask_truth(frame) if by_mask else frame_truth(frame, cfg.protocol)
        protocol_pixels += int(truth.scored.sum())
        class_names.update({int(v["class_id"]): v["class_name"] for v in frame.record["instances"].values()})
        scores["nrc"].add(frame.key, truth, codes)
        described.add(codes[frame.inst > 0], truth.classes[frame.inst > 0])
        for name, make in baselines.items():
            scores[name].add(frame.key, truth, make(frame, k, rng))
    codes_used = code_table(described, class_names) if described.pixels else unlabelled_code_table(pixels)
    write_json_atomic(out / CLASSES, {
        "method": "nrc", "pixels": "every pixel with an instance of the evaluated frames, whatever the protocol",
        "classes": class_table(described, class_names), "codes": codes_used})
    write_bytes_atomic(out / SHEET, png(categories_sheet(crops, codes_used)))
    nrc = scores.pop("nrc")
    why = {} if protocol_pixels or not nrc.per_frame else {"nothing_scored": why_nothing_scored(cfg.protocol, class_names)}
    return {"frames": len(rows), "scored_frames": len(nrc.per_frame), "active_codes": k,
            "truth": "mask" if by_mask else "instances", **why, **nrc.summary(),
            "baselines": {name: s.summary() for name, s in scores.items()},
            "global_kmeans": {"clusters": len(global_kmeans.centres), "samples": cfg.kmeans_samples, "seed": cfg.seed}}

"""Segmentations NRC is compared with, each with as many segments as NRC has active codes.

Per frame (their labels mean nothing across frames): k-means on pixel colour, on colour and
position, and a random labeling. Across frames: ``GlobalColourKMeans``, one k-means on colour
fitted over the pooled pixels of all evaluated frames, whose clusters are the same in every
frame, so that colour competes with NRC's codes on the cross-frame metrics too.
"""

from __future__ import annotations

import math
from typing import Callable, Iterable

import cv2
import numpy as np

from nrc_data.contract.records import Frame


def kmeans(x: np.ndarray, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(labels (N,), centres (k', F)) of OpenCV's k-means++ on points (N, F) float32, with
    k' = k or fewer where there are fewer distinct points; the same for the same seed."""
    cv2.setRNGSeed(seed)
    k = max(1, min(k, len(np.unique(x, axis=0))))
    _, labels, centres = cv2.kmeans(x, k, None, (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3), 1,
                                    cv2.KMEANS_PP_CENTERS)
    return labels.ravel(), centres


def colours(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H * W, 3) float32 in [0, 1]."""
    return rgb.reshape(-1, 3).astype(np.float32) / 255.0


def kmeans_labels(frame: Frame, k: int, with_position: bool, seed: int = 0) -> np.ndarray:
    """(H, W) k-means clusters of one frame's pixel colour (optionally with position)."""
    h, w = frame.rgb.shape[:2]
    x = colours(frame.rgb)
    if with_position:
        vv, uu = np.mgrid[0:h, 0:w]
        x = np.concatenate([x, np.stack([uu.ravel() / w, vv.ravel() / h], 1).astype(np.float32)], 1)
    return kmeans(x, k, seed)[0].reshape(h, w)


PER_FRAME_BASELINES: dict[str, Callable[[Frame, int, np.random.Generator], np.ndarray]] = {
    "kmeans_rgb": lambda f, k, rng: kmeans_labels(f, k, with_position=False),
    "kmeans_rgb_xy": lambda f, k, rng: kmeans_labels(f, k, with_position=True),
    "random": lambda f, k, rng: rng.integers(0, max(k, 1), f.rgb.shape[:2]),
}


class GlobalColourKMeans:
    """k-means on pixel colour fitted once over the pixels of many frames; every frame's
    pixels then take their nearest centre."""

    def __init__(self, centres: np.ndarray):
        self.centres = np.asarray(centres, np.float32)  # (k, 3) colours in [0, 1]

    @classmethod
    def fit(cls, images: Iterable[np.ndarray], frames: int, k: int, samples: int = 100_000,
            seed: int = 0) -> "GlobalColourKMeans":
        """Fit on a seeded subsample of the pooled pixels of ``images`` ((H, W, 3) uint8, a
        ``frames`` of them): ``samples / frames`` pixels drawn from each, without replacement."""
        if samples < 1:
            raise ValueError(f"global k-means: samples must be at least 1, got {samples}")
        rng = np.random.default_rng(seed)
        per_frame = math.ceil(samples / max(frames, 1))
        pooled = []
        for rgb in images:
            x = colours(rgb)
            pooled.append(x[rng.choice(len(x), min(per_frame, len(x)), replace=False)])
        if not pooled:
            raise ValueError("global k-means: no frames to fit on")
        return cls(kmeans(np.concatenate(pooled), k, seed)[1])

    def labels(self, rgb: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """(H, W) int64 index of the nearest centre of each pixel of ``rgb`` (H, W, 3) uint8."""
        x = colours(rgb)
        out = np.empty(len(x), np.int64)
        for i in range(0, len(x), chunk):
            d = ((x[i:i + chunk, None, :] - self.centres[None]) ** 2).sum(-1)  # (N, k)
            out[i:i + chunk] = d.argmin(1)
        return out.reshape(rgb.shape[:2])

"""Feature matches between two images that owe nothing to the stored cameras: OpenCV's SIFT,
Lowe's ratio test, mutual nearest neighbours, and the inliers of a fundamental matrix that
RANSAC fits to the matches alone. The pose check (datasets.poses) then measures how far
these inliers lie from the epipolar lines the stored cameras imply.

Pixel coordinates are the contract's (continuous, pixel (u, v) centred at (u + 0.5, v + 0.5)):
OpenCV's keypoints sit at integer pixel centres, so 0.5 is added.

Each filter is there for a reason measured on the simulator's 256 px frames (walls of
repeated procedural texture): with the ratio test at 0.8 alone, RANSAC fitted a fundamental
matrix to shifted repeats and a right pose measured 21 px; with ratio 0.75 and mutual
matches the largest right pair measured 0.65 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_MATCHES = 8  # the eight-point algorithm's minimum: fewer matches fit no fundamental matrix


@dataclass
class Features:
    """An image's keypoints, (N, 2) contract pixels, and their (N, 128) float32 SIFT descriptors."""

    points: np.ndarray
    descriptors: np.ndarray


def sift_features(rgb: np.ndarray, max_features: int = 4000) -> Features:
    """SIFT keypoints of an (H, W, 3) uint8 RGB image (at most ``max_features``, the strongest)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    keypoints, descriptors = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(grey, None)
    points = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2) + 0.5
    return Features(points, np.zeros((0, 128), np.float32) if descriptors is None else descriptors)


def mutual_matches(a: Features, b: Features, ratio: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) points of ``a`` and their (M, 2) matches in ``b``: pairs whose descriptors are each
    other's nearest neighbours and pass the ratio test (nearest closer than ``ratio`` times the
    second nearest) in a's direction."""
    if len(a.points) < 2 or len(b.points) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(a.descriptors, b.descriptors, k=2)
    backward = {m.queryIdx: m.trainIdx for m in matcher.match(b.descriptors, a.descriptors)}
    kept = [(m.queryIdx, m.trainIdx) for m, second in (pair for pair in forward if len(pair) == 2)
            if m.distance < ratio * second.distance and backward.get(m.trainIdx) == m.queryIdx]
    ia, ib = (np.array(column, np.int64) for column in zip(*kept)) if kept else (np.zeros(0, np.int64),) * 2
    return a.points[ia], b.points[ib]


def ransac_inliers(points_a: np.ndarray, points_b: np.ndarray, threshold: float, seed: int = 0) -> np.ndarray:
    """(M,) bool: the matches (M, 2) <-> (M, 2) that a fundamental matrix fitted by RANSAC
    (``threshold`` px from its epipolar lines, 99.9% confidence) keeps; all False below
    MIN_MATCHES or where RANSAC finds none. OpenCV's RANSAC draws from its global generator:
    seeded here, so the same images give the same inliers."""
    if len(points_a) < MIN_MATCHES:
        return np.zeros(len(points_a), bool)
    cv2.setRNGSeed(seed)
    F, mask = cv2.findFundamentalMat(points_a, points_b, cv2.FM_RANSAC, threshold, 0.999)
    if F is None or mask is None or F.shape != (3, 3):  # 7 points can give 3 solutions stacked: none here
        return np.zeros(len(points_a), bool)
    return mask.ravel().astype(bool)

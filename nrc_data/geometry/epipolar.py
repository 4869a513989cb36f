"""Two-view geometry without depth: where a target pixel's match may lie in the source.

A target pixel's ray, seen from the source camera, is a line: the epipolar line l = F x
(x = (u, v, 1) in the target, a point x' of the source on it when x'^T F x = 0). It needs only
the intrinsics and the poses, so it checks the poses of frames that have no depth. Pixel
coordinates are continuous, as ``camera.project_points`` gives them: the centre of pixel
(u, v) is (u + 0.5, v + 0.5). With no baseline (a pure rotation) every depth projects to one
point, the rotation's homography of the pixel.
"""

from __future__ import annotations

import numpy as np

from .camera import invert_pose

MIN_BASELINE = 1e-9  # below this, two centres are one: a pure rotation, no epipolar line


def relative_pose(tgt_c2w: np.ndarray, src_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)) taking target-camera points to source-camera points: X_s = R X_t + t."""
    rel = invert_pose(np.asarray(src_c2w, np.float64)) @ np.asarray(tgt_c2w, np.float64)
    return rel[:3, :3], rel[:3, 3]


def fundamental_matrix(K_tgt, tgt_c2w, K_src, src_c2w) -> np.ndarray:
    """(3, 3) F with x_src^T F x_tgt = 0 for the pixels (u, v, 1) of one point seen in both views
    (E = [t]x R, F = K_src^-T E K_tgt^-1); zero for a pure rotation."""
    R, t = relative_pose(tgt_c2w, src_c2w)
    t_cross = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(np.asarray(K_src, np.float64)).T @ t_cross @ R @ np.linalg.inv(np.asarray(K_tgt, np.float64))


def epipolar_lines(points: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(N, 3) lines (a, b, c), a u + b v + c = 0 with a^2 + b^2 = 1, in the source, of (N, 2)
    target pixels (as OpenCV's computeCorrespondEpilines with whichImage 1). A pixel at the
    target's epipole (its ray passes through the source's centre, as straight ahead in a
    forward move) has no line: NaN (its matches all lie at the source's ``epipole``)."""
    lines = np.c_[points, np.ones(len(points))] @ np.asarray(F).T
    norm = np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(norm > 1e-12 * np.abs(lines).max(initial=1.0), lines / norm, np.nan)


def epipole(tgt_c2w, K_src, src_c2w) -> np.ndarray | None:
    """(2,) the target camera's centre in source pixels (where every epipolar line meets; in
    front of the source or behind it), or None when it lies in the source's focal plane."""
    world2src = invert_pose(np.asarray(src_c2w, np.float64))
    x = np.asarray(K_src, np.float64) @ (world2src[:3, :3] @ np.asarray(tgt_c2w, np.float64)[:3, 3] + world2src[:3, 3])
    return None if abs(x[2]) < 1e-12 else x[:2] / x[2]


def rotation_matches(points: np.ndarray, K_tgt, tgt_c2w, K_src, src_c2w) -> np.ndarray:
    """(N, 2) source pixels of (N, 2) target pixels under a pure rotation (any depth), by the
    homography K_src R K_tgt^-1; NaN where the pixel's ray points behind the source camera (a
    turn of more than 90 degrees: the source does not see it)."""
    R, _ = relative_pose(tgt_c2w, src_c2w)
    H = np.asarray(K_src, np.float64) @ R @ np.linalg.inv(np.asarray(K_tgt, np.float64))
    mapped = np.c_[points, np.ones(len(points))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(mapped[:, 2:] > 1e-12, mapped[:, :2] / mapped[:, 2:], np.nan)


def clip_line(line: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The two ends (2,) of line (a, b, c) inside the image [0, width] x [0, height], or None if
    it misses the image."""
    a, b, c = line
    ends = []
    if abs(b) > 1e-12:  # crossings of the left and right edges
        ends += [(x, -(a * x + c) / b) for x in (0.0, width)]
    if abs(a) > 1e-12:  # of the top and bottom edges
        ends += [(-(b * y + c) / a, y) for y in (0.0, height)]
    inside = sorted({(round(x, 9), round(y, 9)) for x, y in ends
                     if -1e-9 <= x <= width + 1e-9 and -1e-9 <= y <= height + 1e-9})
    if len(inside) < 2:
        return None
    return np.array(inside[0]), np.array(inside[-1])


def epipolar_distances(points_tgt: np.ndarray, points_src: np.ndarray, K_tgt, tgt_c2w, K_src, src_c2w) -> np.ndarray:
    """(N,) how far matches (N, 2) <-> (N, 2) lie from what the cameras imply, in pixels: the
    mean of each point's distance to its match's epipolar line (in the source, and back in the
    target); under a pure rotation, where there is no line, the mean distance of each point
    from where the rotation's homography takes its match. NaN for a point whose line is not
    defined (its ray passes through the other camera's centre)."""
    _, t = relative_pose(tgt_c2w, src_c2w)
    if np.linalg.norm(t) < MIN_BASELINE:
        there = rotation_matches(points_tgt, K_tgt, tgt_c2w, K_src, src_c2w)
        back = rotation_matches(points_src, K_src, src_c2w, K_tgt, tgt_c2w)
        return (np.linalg.norm(there - points_src, axis=1) + np.linalg.norm(back - points_tgt, axis=1)) / 2
    F = fundamental_matrix(K_tgt, tgt_c2w, K_src, src_c2w)
    in_src = epipolar_lines(points_tgt, F)
    in_tgt = epipolar_lines(points_src, F.T)
    return (_line_distances(in_src, points_src) + _line_distances(in_tgt, points_tgt)) / 2


def _line_distances(lines: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) distances of (N, 2) points from their (N, 3) unit-normal lines."""
    return np.abs(np.einsum("ni,ni->n", lines[:, :2], points) + lines[:, 2])

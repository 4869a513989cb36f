"""Frame pairs: sliding windows and pairs drawn in each window, or each view's nearest views;
their geometry, co-visibility, splits by scene.

All functions work on index rows (poses and ids) as numpy arrays, so planning pairs for the
paper's 1.5M frames takes seconds; only co-visibility needs a target depth map.
"""

from __future__ import annotations

import hashlib
import math
import re

import numpy as np

from nrc_data.run.errors import ConfigError

from .camera import backproject_depth, project_points


def window_starts(n_frames: int, window: int, stride: int) -> np.ndarray:
    """First frame of each window [i, i + window) of a video of ``n_frames``."""
    if n_frames < window:
        return np.zeros(0, np.int64)
    return np.arange(0, n_frames - window + 1, stride)


def draw_pairs(n_frames: int, window: int, stride: int, pairs_per_window: int, rng: np.random.Generator) -> np.ndarray:
    """(P, 2) (source, target) frame indices: per window, distinct ordered pairs of distinct
    frames drawn with ``rng``; a pair drawn again in an overlapping window is kept once."""
    starts = window_starts(n_frames, window, stride)
    ordered = np.array([(a, b) for a in range(window) for b in range(window) if a != b])  # (O, 2)
    if pairs_per_window > len(ordered):
        raise ConfigError("pairs_per_window", f"{pairs_per_window} exceeds the {len(ordered)} ordered pairs of a window of {window}")
    if len(starts) == 0:
        return np.zeros((0, 2), np.int64)
    picks = np.argsort(rng.random((len(starts), len(ordered))), axis=1)[:, :pairs_per_window]  # (Wn, P)
    pairs = (starts[:, None, None] + ordered[picks]).reshape(-1, 2)
    _, first = np.unique(pairs[:, 0] * n_frames + pairs[:, 1], return_index=True)
    return pairs[np.sort(first)]


def optical_axis_angles(src_c2w: np.ndarray, tgt_c2w: np.ndarray) -> np.ndarray:
    """(P,) degrees between the optical axes of (P, 4, 4) camera pairs."""
    za, zb = src_c2w[:, :3, 2], tgt_c2w[:, :3, 2]
    cos = np.einsum("pi,pi->p", za, zb) / (np.linalg.norm(za, axis=1) * np.linalg.norm(zb, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def baselines(src_c2w: np.ndarray, tgt_c2w: np.ndarray) -> np.ndarray:
    """(P,) distances between the camera centres (metres, or an imported world's units)."""
    return np.linalg.norm(src_c2w[:, :3, 3] - tgt_c2w[:, :3, 3], axis=1)


# The pair geometry as the plan records it: rounded below the poses' float32 precision, so that
# 30-degree turns measure exactly 30 and ties between views are exact.
def pair_angles(src_c2w: np.ndarray, tgt_c2w: np.ndarray) -> np.ndarray:
    """(P,) ``optical_axis_angles`` rounded to 1e-4 degrees."""
    return np.round(optical_axis_angles(src_c2w, tgt_c2w), 4)


def pair_baselines(src_c2w: np.ndarray, tgt_c2w: np.ndarray) -> np.ndarray:
    """(P,) ``baselines`` rounded to 1e-5."""
    return np.round(baselines(src_c2w, tgt_c2w), 5)


NEAREST_BLOCK = 1 << 20  # (target, source) candidates ranked at once: ~50 MB of arrays


def nearest_pairs(cam2world: np.ndarray, k: int, max_angle: float | None = None,
                  min_baseline: float | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """(P, 2) (source, target) positions into ``cam2world`` (N, 4, 4), the views of one scene:
    every view a target, its sources the (at most) ``k`` other views with the smallest angle
    between optical axes (ties by the distance between camera centres, then by position),
    among those within ``max_angle`` degrees and at least ``min_baseline`` apart (angles and
    distances rounded as ``pair_angles`` and ``pair_baselines`` round them). Rows by target,
    then by rank. Also the counts of ordered pairs: all N (N - 1) "candidates",
    "after_angle_filter", and "after_baseline_filter" (within the angle too).

    Targets are ranked a block at a time (NEAREST_BLOCK candidates): each block's angles and
    distances as (T, N) matrices, and only the views up to each target's k-th smallest angle
    sorted, so memory stays bounded whatever the scene's size; the time is that of N x N angles."""
    n = len(cam2world)
    axes = cam2world[:, :3, 2] / np.linalg.norm(cam2world[:, :3, 2], axis=1, keepdims=True)
    centres = cam2world[:, :3, 3]
    counts = {"candidates": n * (n - 1), "after_angle_filter": 0, "after_baseline_filter": 0}
    chunks = [np.zeros((0, 2), np.int64)]
    k, per_block = min(k, n - 1), max(1, NEAREST_BLOCK // max(n, 1))
    for start in range(0, n if k > 0 else 0, per_block):
        tgt = np.arange(start, min(n, start + per_block))
        angle = np.round(np.degrees(np.arccos(np.clip(axes[tgt] @ axes.T, -1.0, 1.0))), 4)  # (T, N)
        ok = np.ones(angle.shape, bool) if max_angle is None else angle <= max_angle
        ok[np.arange(len(tgt)), tgt] = False  # not a view with itself
        counts["after_angle_filter"] += int(ok.sum())
        if min_baseline is not None:
            ok &= np.round(np.sqrt(((centres[tgt, None] - centres[None]) ** 2).sum(-1)), 5) >= min_baseline
        counts["after_baseline_filter"] += int(ok.sum())
        key = np.where(ok, angle, np.inf)
        kth = np.partition(key, k - 1, axis=1)[:, k - 1:k]  # (T, 1): each target's k-th smallest angle
        rows, cols = np.nonzero(ok & (key <= kth))  # those views, ties at the k-th included
        order = np.lexsort((cols, _distances(centres[tgt[rows]], centres[cols]), angle[rows, cols], rows))
        rows, cols = rows[order], cols[order]
        keep = rank_within(rows) < k
        chunks.append(np.stack([cols[keep], tgt[rows[keep]]], 1))
    return np.concatenate(chunks), counts


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) distances between (P, 3) points, rounded as ``pair_baselines`` rounds them."""
    return np.round(np.linalg.norm(a - b, axis=1), 5)


def rank_within(groups: np.ndarray) -> np.ndarray:
    """(P,) each element's position within its run of equal values of ``groups`` (P,)."""
    if len(groups) == 0:
        return np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])
    return np.arange(len(groups)) - np.repeat(starts, np.diff(np.r_[starts, len(groups)]))


COVISIBILITY_GRID = 128  # target pixels sampled along the shorter side, at least (see covisibility_step)


def covisibility_step(width: int, height: int) -> int:
    """The grid step (pixels) co-visibility samples a target of ``width`` x ``height`` with:
    the largest keeping COVISIBILITY_GRID samples along its shorter side (1, every pixel, for
    frames of up to 255 px; 3 at 640 x 480; 8 at 1920 x 1080).

    Co-visibility is a fraction of pixels; the centre pixel of each step x step block stands
    for its block, so only blocks that the visible region's boundary crosses can be miscounted,
    each by at most its own area: a straight boundary across the image moves the fraction by
    at most about step / (2 x the side it crosses) (~0.003 at 640 x 480), and measured on
    640 x 480 room pairs every pair stays within 0.02 of the full-resolution value (BENCHMARKS.md)."""
    return max(1, min(width, height) // COVISIBILITY_GRID)


def target_points(tgt_depth: np.ndarray, K_tgt: np.ndarray, tgt_c2w: np.ndarray, step: int = 1) -> np.ndarray:
    """(M, 3) world points of the target pixels with valid depth (every ``step``-th pixel of
    each row and column, as ``camera.backproject_depth`` takes them)."""
    points = backproject_depth(tgt_depth, K_tgt, tgt_c2w, step)
    return points[tgt_depth[step // 2::step, step // 2::step] > 0]


def visible_share(points: np.ndarray, K_src: np.ndarray, src_c2w: np.ndarray, src_size: tuple[int, int]) -> float:
    """Fraction of (M, 3) world ``points`` that project inside the source image (``src_size``
    = (W, H)) with positive depth; 0 if there are none."""
    if len(points) == 0:
        return 0.0
    uv, z = project_points(points, K_src, src_c2w)
    w, h = src_size
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return float(inside.sum()) / len(points)


def covisibility(tgt_depth: np.ndarray, K_tgt: np.ndarray, tgt_c2w: np.ndarray,
                 K_src: np.ndarray, src_c2w: np.ndarray, src_size: tuple[int, int], step: int = 1) -> float:
    """Fraction of target pixels with valid depth whose back-projected point projects inside
    the source image (``src_size`` = (W, H)) with positive depth; 0 if no pixel has depth.
    ``step`` > 1 counts every step-th pixel of each row and column (``covisibility_step``)."""
    return visible_share(target_points(tgt_depth, K_tgt, tgt_c2w, step), K_src, src_c2w, src_size)


_SPLIT_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def parse_split(text: str) -> dict[str, float]:
    """``"train=0.9,val=0.05,test=0.05"`` to an ordered {name: fraction} summing to 1."""
    out: dict[str, float] = {}
    for part in text.split(","):
        name, sep, value = part.strip().partition("=")
        try:
            fraction = float(value)
        except ValueError:
            fraction = -1.0
        if not sep or not _SPLIT_NAME.match(name) or not 0 <= fraction <= 1 or name in out:
            raise ConfigError("split", f"must look like train=0.9,val=0.05,test=0.05, got {text!r}")
        out[name] = fraction
    if not math.isclose(sum(out.values()), 1.0, abs_tol=1e-6):
        raise ConfigError("split", f"fractions must sum to 1, got {sum(out.values()):g} in {text!r}")
    return out


def format_split(split) -> str:
    """(name, fraction) pairs (or a dict) as ``parse_split`` reads them: ``"train=0.9,val=0.05,test=0.05"``."""
    return ",".join(f"{name}={fraction:g}" for name, fraction in dict(split).items())


def split_scenes(scenes: list[int], split: dict[str, float], seed: int,
                 names: dict[int, str] | None = None) -> dict[str, list[int]]:
    """Disjoint scene lists per split, drawn with ``seed``.

    Scenes with source ``names`` (imports) each fall in a split by their name and the seed
    alone (``split_of_name``), so adding or removing a scene moves no other between splits;
    with few scenes a split may get none. Scenes without names (collected: scene ids) are
    permuted with the seed and cut by the fractions: every split with a positive fraction gets
    at least one scene when there are enough scenes (largest remainder otherwise)."""
    if names is not None:
        out: dict[str, list[int]] = {name: [] for name in split}
        for scene in sorted(scenes):
            out[split_of_name(names[scene], split, seed)].append(scene)
        return out
    scenes = sorted(scenes)
    order = np.random.default_rng([seed, 0x5911]).permutation(len(scenes))
    names = list(split)
    exact = np.array([split[n] * len(scenes) for n in names])
    counts = np.floor(exact).astype(int)
    for i in np.argsort(-(exact - counts), kind="stable")[: len(scenes) - counts.sum()]:
        counts[i] += 1
    wanted = [i for i, n in enumerate(names) if split[n] > 0]
    for i in wanted:  # lend a scene from the largest split to an empty one
        if counts[i] == 0 and len(scenes) >= len(wanted):
            counts[int(np.argmax(counts))] -= 1
            counts[i] += 1
    out, at = {}, 0
    for name, count in zip(names, counts):
        out[name] = sorted(scenes[j] for j in order[at:at + count])
        at += count
    return out


def split_of_name(name: str, split: dict[str, float], seed: int) -> str:
    """The split a scene named ``name`` falls in: u = the first 8 bytes of sha256(seed, name)
    as a fraction of 2^64, in [0, 1), lands in the split whose share of [0, 1) (its fraction,
    in the splits' order) holds it."""
    digest = hashlib.sha256(f"{seed}\0{name}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2.0**64
    wanted = [n for n, fraction in split.items() if fraction > 0]
    upper = 0.0
    for n in wanted:
        upper += split[n]
        if u < upper:
            return n
    return wanted[-1]  # the fractions' sum rounded below u


def empty_splits(splits: dict[str, list[int]], split: dict[str, float]) -> list[str]:
    """The splits with a positive fraction that got no scene."""
    return [name for name, fraction in split.items() if fraction > 0 and not splits.get(name)]


def no_scene_message(empty: list[str], split: dict[str, float], seed: int, names: dict[int, str] | None,
                     scenes: int) -> str:
    """Why the ``empty`` splits got no scene, and what would give them one: "val, test: no
    scene of the 2 (...)"."""
    which = f"{', '.join(empty)}: no scene of the {scenes}"
    wanted = sum(1 for fraction in split.values() if fraction > 0)
    if names is None or scenes < wanted:
        return f"{which} ({wanted} splits need at least {wanted} scenes; `split` train=1 puts every scene in train)"
    for other in range(seed + 1, seed + 1001):  # cheap: a hash per scene and seed
        if not empty_splits(split_scenes(list(names), split, other, names), split):
            hint = f"`seed` {other} gives every split a scene"
            break
    else:
        hint = "change the fractions or import more scenes"
    return f"{which} (each falls in a split by its source name and `seed`; {hint})"

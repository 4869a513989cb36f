"""``nrc-data verify --poses``: do the stored cameras agree with the images?

Every frame is checked against a few other views of its scene: the previous and next frame
of its video (chosen without its pose, so that a frame whose pose is wrong still meets the
views its image shares content with) and its ``views`` nearest views by camera centre among
those whose optical axes are within ``max_angle``. Each such pair is measured two ways:

- *features* (any frame): SIFT matches, kept by the ratio test, mutual nearest neighbours and
  the inliers of a fundamental matrix RANSAC fits to the matches alone (geometry.matches), so
  that the inliers owe nothing to the stored cameras; the pair's figure is the median over
  its inliers of their distance, in pixels, from the epipolar lines the stored K and
  cam2world imply (geometry.epipolar). A pair with fewer than ``min_inliers`` inliers
  (textureless or small images, views that share nothing) is *unmeasured*.
- *depth warp* (both frames with depth): each frame's pixels are carried through its depth and
  the stored cameras into the other view, and the mean absolute colour difference there is
  compared with the difference at the same pixels with no motion at all; the figure is
  their ratio (right cameras: well below 1; wrong ones: about 1 or more). A pair is
  unmeasured where less than ``min_overlap`` of the pixels land in the other view or the two
  images differ by less than ``min_motion`` grey levels without motion (then nothing tells a
  right warp from none).

A frame's figure of each kind is the lower median of its measured pairs' (of an even count,
the lower middle value: a neighbour of a wrong frame, one bad pair of two, keeps the figure of
its good one). The rule that names a frame (``name_frames``): its figure exceeds the scene's
median m of the frames' figures by more than max(``floor``, ``mads`` x 1.4826 MAD) (MAD: the
median absolute deviation of the frames' figures, which a few wrong frames do not move; the
floor keeps a scene of right poses from naming its noisiest frame). Frames are named one at a
time, first the one with the most pairs past the threshold, then the farthest past it, and a
named frame's pairs then no longer count for its partners: a wrong pose spoils its
neighbours' pairs too, and each of them keeps its own figure from its other pairs. The
scene's median and 90th percentile are then over its frames' figures without those pairs; a
scene whose frames not named still have a median past the floor (2 px; a warp ratio of 0.8)
is named as a whole: a convention or unit wrong for every frame moves the median, not the
outliers. A frame without a measured pair is unmeasured: neither passed nor named.

What the two measures cannot see: epipolar geometry does not change when a camera moves
along the line of motion, nor (under a forward move, whose lines all run through the image
centre) when its focal length is wrong; the depth warp sees both. And a camera level with
the floor, turned about the vertical only, has R^T = R in the contract's axes (its rotation
is symmetric): a transposed rotation shows only in a camera that pitches or rolls.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from nrc_data.contract.fields import DEPTH, RGB
from nrc_data.contract.manifest import load_index, load_manifest, refuse_unposed, scene_names
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame
from nrc_data.geometry.epipolar import epipolar_distances
from nrc_data.geometry.matches import mutual_matches, ransac_inliers, sift_features
from nrc_data.run.executor import LocalExecutor, tally
from nrc_data.run.typed import check_ranges

from .pose_judge import FrameFigures, PairFigures, SceneFigures, judge_scene, named_why, scene_line, scene_name
from .preview import pair_strip, warp_source_to_target, write_sheet

JOB_PAIRS = 64  # pairs per job: a scene's pairs, in order, cut into jobs for the workers
MARKED = 5  # inliers drawn per pair in the sheet of the worst pairs (preview's five colours)


@dataclass(frozen=True)
class PoseCheckConfig:
    """How ``check_poses`` pairs and measures frames, and when it names one."""

    views: int = 2
    """nearest views by camera centre paired with each frame, besides its video's previous and
    next frame; in [0, inf)"""
    max_angle: float = 60.0
    """degrees: the largest angle between the optical axes of a frame and a nearest view; in (0, 180]"""
    ratio: float = 0.75
    """Lowe's ratio test: a match's descriptor distance below this share of the second nearest's;
    in (0, 1)"""
    ransac_px: float = 1.0
    """RANSAC's inlier distance from the fitted epipolar lines at 1000 px of image width (it scales
    with the width, never below this); in (0, inf)"""
    min_inliers: int = 15
    """RANSAC inliers a pair needs to be measured by its features; fewer: unmeasured; in [8, inf)"""
    floor_px: float = 2.0
    """pixels: the least excess over the scene's median epipolar error that names a frame, and the
    median that names a scene; in [0, inf)"""
    floor_warp: float = 0.5
    """the least excess over the scene's median warp ratio that names a frame; in [0, inf)"""
    scene_warp: float = 0.8
    """a scene whose median warp ratio exceeds this is named as a whole; in [0, inf)"""
    mads: float = 5.0
    """how many robust standard deviations (1.4826 MAD) past the scene's median name a frame; in [0, inf)"""
    min_overlap: float = 0.2
    """share of a frame's pixels its depth must carry into the other view for a warp to measure; in [0, 1]"""
    min_motion: float = 4.0
    """grey levels (0-255): the least mean colour difference without motion for a warp to measure;
    in [0, 255]"""
    worst: int = 8
    """pairs drawn in the sheet of the worst pairs; in [1, inf)"""

    def __post_init__(self):
        check_ranges(self)


@dataclass
class PoseReport:
    scenes: list[SceneFigures]
    frames: list[FrameFigures]
    pairs: list[PairFigures]
    config: PoseCheckConfig

    @property
    def ok(self) -> bool:
        return not any(s.named or s.suspect for s in self.scenes)

    def to_dict(self) -> dict:
        pairs = [{k: v for k, v in asdict(p).items() if k != "marked"} for p in self.pairs]
        return {"config": asdict(self.config), "scenes": [asdict(s) for s in self.scenes],
                "frames": [asdict(f) for f in self.frames], "pairs": pairs}

    def lines(self) -> list[str]:
        """A line per scene: frames measured, its figures, how many frames it named."""
        return [scene_line(s) for s in self.scenes]

    def problems(self, root: Path) -> list[str]:
        """A line per suspect scene and per named frame, naming the dataset."""
        out = []
        for s in self.scenes:
            if s.suspect:
                out.append(f"{root}: scene {scene_name(s)}: {s.suspect}")
            out += [f"{root}: frame {named['key']}: {named_why(named, s)}" for named in s.named]
        return out


def check_poses(root: Path, cfg: PoseCheckConfig = PoseCheckConfig(), workers: int = 1,
                progress: Callable[[int, int], None] | None = None) -> PoseReport:
    """Check every frame of the frame dataset at ``root`` against its nearest views (see the
    module); ``progress(pairs done, pairs)`` as jobs end."""
    root = Path(root)
    manifest = load_manifest(root, kind="frames")
    refuse_unposed(root, manifest, "--poses checks poses against the images")
    table = load_index(root, manifest)
    rows = table.to_pylist()
    by_scene: dict[int, list[int]] = {}
    for i, row in enumerate(rows):
        by_scene.setdefault(row["scene"], []).append(i)
    planned = {scene: view_pairs(rows, positions, cfg) for scene, positions in sorted(by_scene.items())}
    figures: list[PairFigures] = []
    add = tally(progress or (lambda done, total: None), sum(len(p) for p in planned.values()))

    def done(result: list[PairFigures]) -> None:
        figures.extend(result)
        add(len(result))

    LocalExecutor(workers).map(measure_pairs, _jobs(root, rows, planned, cfg), done)
    order = {(p.a, p.b): p for p in figures}
    names = scene_names(manifest) or {}
    scenes, frames, pairs = [], [], []
    for scene, positions in sorted(by_scene.items()):
        keys = [(rows[i]["key"], rows[i]["video"], rows[i]["t"]) for i in positions]
        scene_pairs = [order[(rows[a]["key"], rows[b]["key"])] for a, b in planned[scene]]
        figures_of_scene, frames_of_scene = judge_scene(scene, names.get(scene), rows[positions[0]]["width"], keys,
                                                        scene_pairs, cfg)
        scenes.append(figures_of_scene)
        frames += frames_of_scene
        pairs += scene_pairs
    return PoseReport(scenes, frames, pairs, cfg)


# --- which pairs ---------------------------------------------------------------------------

def view_pairs(rows: list[dict], positions: list[int], cfg: PoseCheckConfig) -> list[tuple[int, int]]:
    """The pairs (a, b) of row positions, a < b, to check in one scene: consecutive frames of
    each video, and each frame with its ``cfg.views`` nearest views by camera centre among
    those within ``cfg.max_angle`` (ties by position)."""
    pairs: set[tuple[int, int]] = set()
    by_video = sorted(positions, key=lambda i: (rows[i]["video"], rows[i]["t"]))
    for a, b in zip(by_video, by_video[1:]):
        if rows[a]["video"] == rows[b]["video"]:
            pairs.add((min(a, b), max(a, b)))
    poses = np.array([rows[i]["cam2world"] for i in positions], np.float64).reshape(-1, 4, 4)
    for a, b in nearest_views(poses, cfg.views, cfg.max_angle):
        pairs.add((min(positions[a], positions[b]), max(positions[a], positions[b])))
    return sorted(pairs)


def nearest_views(cam2world: np.ndarray, k: int, max_angle: float, block: int = 1024) -> list[tuple[int, int]]:
    """(frame, view) positions into ``cam2world`` (N, 4, 4): each frame's ``k`` nearest other
    views by distance between camera centres, among those whose optical axes are within
    ``max_angle`` degrees; a block of frames at a time, so memory stays (block, N)."""
    n = len(cam2world)
    axes = cam2world[:, :3, 2] / np.linalg.norm(cam2world[:, :3, 2], axis=1, keepdims=True)
    centres = cam2world[:, :3, 3]
    out = []
    for start in range(0, n if k > 0 else 0, block):
        frames = np.arange(start, min(n, start + block))
        angle = np.degrees(np.arccos(np.clip(axes[frames] @ axes.T, -1.0, 1.0)))  # (T, N)
        distance = np.linalg.norm(centres[frames, None] - centres[None], axis=-1)
        ok = angle <= max_angle
        ok[np.arange(len(frames)), frames] = False
        ranked = np.argsort(np.where(ok, distance, np.inf), axis=1, kind="stable")[:, :k]
        out += [(int(f), int(v)) for f, views in zip(frames, ranked) for v in views if ok[f - start, v]]
    return out


def _jobs(root: Path, rows: list[dict], planned: dict[int, list[tuple[int, int]]], cfg: PoseCheckConfig):
    """Each scene's pairs in order, JOB_PAIRS at a time, with the index rows they read."""
    for pairs in planned.values():
        for start in range(0, len(pairs), JOB_PAIRS):
            chunk = pairs[start:start + JOB_PAIRS]
            needed = sorted({i for pair in chunk for i in pair})
            local = {i: j for j, i in enumerate(needed)}
            yield str(root), [rows[i] for i in needed], [(local[a], local[b]) for a, b in chunk], cfg


# --- measuring a pair ------------------------------------------------------------------------

def measure_pairs(root: str, rows: list[dict], pairs: list[tuple[int, int]], cfg: PoseCheckConfig) -> list[PairFigures]:
    """One job: the figures of ``pairs`` (positions into ``rows``), frames decoded as needed
    (a few at a time) and each frame's features found once."""
    with FrameReader(Path(root)) as reader:
        @functools.lru_cache(maxsize=4)
        def frame(i: int) -> Frame:
            return reader.frame(rows[i], fields=(RGB.name, DEPTH.name), float_dtype=np.float32)

        @functools.lru_cache(maxsize=None)
        def features(i: int):
            return sift_features(frame(i).rgb)

        return [measure_pair(frame(a), frame(b), features(a), features(b), cfg) for a, b in pairs]


def measure_pair(a: Frame, b: Frame, features_a, features_b, cfg: PoseCheckConfig) -> PairFigures:
    """The figures of frames ``a`` and ``b`` (their features given): see the module."""
    figures = PairFigures(a.key, b.key)
    cameras = [np.asarray(x, np.float64) for x in (a.record["K"], a.record["cam2world"], b.record["K"],
                                                     b.record["cam2world"])]
    points_a, points_b = mutual_matches(features_a, features_b, cfg.ratio)
    inliers = ransac_inliers(points_a, points_b, cfg.ransac_px * max(1.0, a.rgb.shape[1] / 1000))
    figures.inliers = int(inliers.sum())
    if figures.inliers >= cfg.min_inliers:
        points_a, points_b = points_a[inliers], points_b[inliers]
        distances = epipolar_distances(points_a, points_b, *cameras)
        defined = np.isfinite(distances)
        if defined.sum() >= cfg.min_inliers:
            figures.epipolar_px = float(np.median(distances[defined]))
            worst = np.argsort(np.where(defined, -distances, np.inf), kind="stable")[:MARKED]
            figures.marked = [[*points_a[i], *points_b[i], float(distances[i])] for i in worst if defined[i]]
    if a.depth is not None and b.depth is not None and a.rgb.shape == b.rgb.shape:
        figures.warp_error, figures.no_motion_error, figures.overlap = warp_errors(a, b)
        if figures.overlap >= cfg.min_overlap and figures.no_motion_error >= cfg.min_motion:
            figures.warp_ratio = figures.warp_error / figures.no_motion_error
    return figures


def warp_errors(a: Frame, b: Frame) -> tuple[float | None, float | None, float]:
    """(warp error, no-motion error, overlap) of two frames of one size with depth: each
    carried into the other's view by its own depth and the stored cameras (preview's warp),
    the mean absolute difference (grey levels, over channels) from the image there, and at the
    same pixels without motion; over the pixels of both directions that land in the other
    view (None where none does), whose share is the overlap. At real sizes a grid of pixels
    is warped, every s-th of each row and column with s = max(1, shorter side // 128), as
    co-visibility counts."""
    step = max(1, min(a.rgb.shape[:2]) // 128)
    warped_errors, still_errors, total = [], [], 0
    for near, far in ((a, b), (b, a)):
        warped, seen = warp_source_to_target(far.rgb, near.depth, far.record["K"], far.record["cam2world"],
                                             near.record["K"], near.record["cam2world"], step)
        grid = (slice(step // 2, None, step),) * 2
        here, still = near.rgb[grid][seen].astype(np.int16), far.rgb[grid][seen].astype(np.int16)
        warped_errors.append(np.abs(warped[seen].astype(np.int16) - here).mean(axis=1))
        still_errors.append(np.abs(still - here).mean(axis=1))
        total += seen.size
    warped_all, still_all = np.concatenate(warped_errors), np.concatenate(still_errors)
    if not len(warped_all):
        return None, None, 0.0
    return float(warped_all.mean()), float(still_all.mean()), len(warped_all) / total


def draw_worst(root: Path, report: PoseReport, out: Path) -> Path | None:
    """A contact sheet (preview's) of the report's worst measured pairs, by their figure as a
    multiple of their scene's threshold: source | target | warp where both frames have depth,
    else the target's worst inliers and their epipolar lines in the source; None (nothing
    written) where no pair was measured."""
    root = Path(root)
    thresholds = {s.scene: s.thresholds for s in report.scenes}
    scenes = {f.key: f.scene for f in report.frames}

    def excess(p: PairFigures) -> float:
        t = thresholds[scenes[p.a]]
        return max((getattr(p, kind) or 0.0) / t[kind] if t[kind] else 0.0 for kind in ("epipolar_px", "warp_ratio"))

    worst = sorted((p for p in report.pairs if p.epipolar_px is not None or p.warp_ratio is not None),
                   key=lambda p: (-excess(p), p.a, p.b))[:report.config.worst]
    if not worst:
        return None
    manifest = load_manifest(root, kind="frames")
    rows = {r["key"]: r for r in load_index(root, manifest).to_pylist()}
    strips = []
    with FrameReader(root) as reader:
        for p in worst:
            tgt, src = (reader.frame(rows[k], fields=(RGB.name, DEPTH.name)) for k in (p.a, p.b))
            marked = np.array(p.marked).reshape(-1, 5)
            figures = ([f"epipolar {p.epipolar_px:.2f} px"] if p.epipolar_px is not None else []) + (
                [f"warp {p.warp_ratio:.2f} of no motion"] if p.warp_ratio is not None else [])
            label = "  ".join([f"{p.a} with {p.b}", *figures])
            strips.append(pair_strip(src, tgt, label, points=marked[:, :2], matches=marked[:, 2:4]))
    return write_sheet(out, strips, "worst pairs of the pose check: source (the second frame) | target (the first) | "
                                    "target depth's warp, or the target's worst inliers and their epipolar lines")

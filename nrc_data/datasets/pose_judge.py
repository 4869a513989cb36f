"""How ``verify --poses`` judges a scene from its pairs' figures (poses.py measures them): the
thresholds past a scene's median that name a frame, the frames named one at a time, the scene
named as a whole, and the lines that say so. The rule is poses.py's docstring's."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .poses import PoseCheckConfig

MAD_TO_SIGMA = 1.4826  # MAD x this estimates a normal distribution's standard deviation


@dataclass
class PairFigures:
    """One checked pair, ``a`` and ``b`` its frames' keys. ``epipolar_px``: the inliers' median
    distance from the stored epipolar lines (None: unmeasured); ``warp_error`` and
    ``no_motion_error`` (mean grey levels) and ``overlap`` where both have depth, ``warp_ratio``
    where that measures; ``marked``: the worst inliers, (a u, a v, b u, b v, distance) each."""

    a: str
    b: str
    inliers: int = 0
    epipolar_px: float | None = None
    warp_error: float | None = None
    no_motion_error: float | None = None
    overlap: float | None = None
    warp_ratio: float | None = None
    marked: list[list[float]] = field(default_factory=list)


@dataclass
class FrameFigures:
    key: str
    scene: int
    video: int
    t: int
    pairs: int
    epipolar_px: float | None = None
    """the lower median over its measured pairs (its pairs with a named frame left out, a named
    frame's own kept)"""
    warp_ratio: float | None = None
    measured_pairs: int = 0
    status: str = "unmeasured"
    """ok, named, or unmeasured"""


@dataclass
class SceneFigures:
    scene: int
    name: str | None
    width: int
    frames: int
    measured: int = 0
    epipolar_px: dict | None = None
    """median and p90 over its frames' figures (FrameFigures'), px"""
    epipolar_share: dict | None = None
    """the same as shares of the image width"""
    warp_ratio: dict | None = None
    thresholds: dict = field(default_factory=dict)
    """the figures past which a frame is named"""
    named: list[dict] = field(default_factory=list)
    """the frames named, in the order named: {"key", "kind" (epipolar_px or warp_ratio), "figure"
    (the frame's figure of that kind when it was named)}"""
    suspect: str | None = None
    """why the scene as a whole is named (its median past the floor), or None"""


# --- judging a scene -------------------------------------------------------------------------

def judge_scene(scene: int, name: str | None, width: int, frames: list[tuple[str, int, int]],
                pairs: list[PairFigures], cfg: PoseCheckConfig) -> tuple[SceneFigures, list[FrameFigures]]:
    """A scene's figures and its frames' (``frames``: (key, video, t) each): the thresholds
    from every frame's figure, the frames they name (``name_frames``), then each frame's
    figure without its pairs with a named frame (a named frame keeps all of its own), the
    scene's median and p90 over those, and the scene named as a whole where the median of
    the frames not named still exceeds its limit."""
    of_frame: dict[str, list[PairFigures]] = {key: [] for key, _, _ in frames}
    for p in pairs:
        of_frame[p.a].append(p)
        of_frame[p.b].append(p)
    out = SceneFigures(scene, name, width, len(frames))
    out.thresholds = {"epipolar_px": _threshold(_frame_medians(of_frame, "epipolar_px", set()), cfg.floor_px, cfg.mads),
                      "warp_ratio": _threshold(_frame_medians(of_frame, "warp_ratio", set()), cfg.floor_warp, cfg.mads)}
    out.named = name_frames(of_frame, out.thresholds)
    named = {n["key"] for n in out.named}
    epipolar, warp = (_frame_medians(of_frame, kind, named) for kind in ("epipolar_px", "warp_ratio"))
    out.epipolar_px, out.warp_ratio = _spread(epipolar), _spread(warp)
    if out.epipolar_px:
        out.epipolar_share = {k: v / width for k, v in out.epipolar_px.items()}
    out.suspect = _suspect({k: v for k, v in epipolar.items() if k not in named},
                           {k: v for k, v in warp.items() if k not in named}, cfg)
    figures = []
    for key, video, t in frames:
        f = FrameFigures(key, scene, video, t, len(of_frame[key]), epipolar.get(key), warp.get(key))
        f.measured_pairs = sum(1 for p in of_frame[key] if p.epipolar_px is not None or p.warp_ratio is not None)
        f.status = "named" if key in named else "ok" if f.measured_pairs else "unmeasured"
        figures.append(f)
    out.measured = sum(1 for f in figures if f.measured_pairs)
    return out, figures


def _suspect(epipolar: dict[str, float], warp: dict[str, float], cfg: PoseCheckConfig) -> str | None:
    """Why a scene is named as a whole (its frames' median past the limit), or None."""
    if epipolar and np.median(list(epipolar.values())) > cfg.floor_px:
        return (f"median epipolar error {np.median(list(epipolar.values())):.2f} px exceeds {cfg.floor_px:g} px: "
                "every pose of the scene is suspect (a convention, a unit, the intrinsics)")
    if warp and np.median(list(warp.values())) > cfg.scene_warp:
        return (f"median depth-warp error {np.median(list(warp.values())):.2f} of no motion's exceeds "
                f"{cfg.scene_warp:g}: every pose of the scene is suspect (a convention, a unit, the depth)")
    return None


def name_frames(of_frame: dict[str, list[PairFigures]], thresholds: dict[str, float | None]) -> list[dict]:
    """The frames whose figure of a kind exceeds its threshold, named one at a time as {"key",
    "kind", "figure"}: first the frame with the most pairs past the threshold, then the
    farthest past it (as a multiple of it); a named frame's pairs are left out of its
    partners' figures from then on. So of a wrong frame and a neighbour whose only measured
    pair is the one they share, the wrong frame (with more bad pairs) is named, and the
    neighbour is left unmeasured."""
    named: list[dict] = []
    while True:
        left_out = {n["key"] for n in named}
        worst, rank = None, (0, 1.0)
        for kind, threshold in thresholds.items():
            if threshold is None:
                continue
            for key, value in _frame_medians(of_frame, kind, left_out).items():
                past = sum(1 for p in _counted(of_frame[key], kind, key, left_out) if getattr(p, kind) > threshold)
                if key not in left_out and value > threshold and (past, value / threshold) > rank:
                    worst, rank = {"key": key, "kind": kind, "figure": value}, (past, value / threshold)
        if worst is None:
            return named
        named.append(worst)


def _counted(pairs: list[PairFigures], kind: str, key: str, left_out: set[str]) -> list[PairFigures]:
    """The pairs of frame ``key`` measured by ``kind``, but those with a frame of ``left_out``."""
    return [p for p in pairs if getattr(p, kind) is not None and not ({p.a, p.b} - {key}) & left_out]


def _frame_medians(of_frame: dict[str, list[PairFigures]], kind: str, left_out: set[str]) -> dict[str, float]:
    """Each frame's lower median (of an even count, the lower middle value) of its pairs'
    measured ``kind``, leaving out pairs with a frame of ``left_out`` other than itself. The
    lower median names a frame only where at least half its pairs disagree: a neighbour of a
    wrong frame, with one bad pair of two, keeps the figure of its good one."""
    out = {}
    for key, pairs in of_frame.items():
        values = sorted(getattr(p, kind) for p in _counted(pairs, kind, key, left_out))
        if values:
            out[key] = float(values[(len(values) - 1) // 2])
    return out


def _spread(values: dict[str, float]) -> dict | None:
    if not values:
        return None
    v = np.array(list(values.values()))
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))}


def _threshold(values: dict[str, float], floor: float, mads: float) -> float | None:
    """m + max(floor, mads x 1.4826 MAD) of the frames' figures; None without any."""
    if not values:
        return None
    v = np.array(list(values.values()))
    m = float(np.median(v))
    return m + max(floor, mads * MAD_TO_SIGMA * float(np.median(np.abs(v - m))))


# --- saying it -------------------------------------------------------------------------------

def scene_name(s: SceneFigures) -> str:
    return f"{s.scene} ({s.name})" if s.name else str(s.scene)


def scene_line(s: SceneFigures) -> str:
    parts = [f"scene {scene_name(s)}: {s.measured} of {s.frames} frames measured"]
    if s.epipolar_px:
        e, share = s.epipolar_px, s.epipolar_share
        parts.append(f"epipolar error median {e['median']:.2f} px ({100 * share['median']:.2f}% of the width), "
                     f"p90 {e['p90']:.2f} px ({100 * share['p90']:.2f}%)")
    if s.warp_ratio:
        parts.append(f"depth-warp error median {s.warp_ratio['median']:.2f} of no motion's, "
                     f"p90 {s.warp_ratio['p90']:.2f}")
    parts.append(f"{len(s.named)} frame(s) named" if s.named else "no frame named")
    return "; ".join(parts)


def named_why(named: dict, s: SceneFigures) -> str:
    threshold = s.thresholds[named["kind"]]
    if named["kind"] == "epipolar_px":
        said = (f"epipolar error {named['figure']:.2f} px, its scene's median {s.epipolar_px['median']:.2f} px "
                f"(named past {threshold:.2f} px)")
    else:
        said = (f"depth-warp error {named['figure']:.2f} of no motion's, its scene's median "
                f"{s.warp_ratio['median']:.2f} (named past {threshold:.2f})")
    return f"{said}: its pose or intrinsics disagree with its image"

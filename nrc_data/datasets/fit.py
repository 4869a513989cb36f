"""Does a frame dataset fit the model: its depths within the renderer's near and far, its frames
small enough to train on? Hints for ``nrc-data ingest``, whose world and image size are the
capture's own (collect's fit by construction), from a sample of its frames.

- Depth: the 1st to 99th percentile of the valid depths of the sampled frames that have depth,
  else the range of their records' ``near_far`` (LLFF's bounds). Where it leaves the renderer's
  [near, far], the world scale that brings it inside (`scale` multiplies camera centres and
  depths alike, so only the ratio far/near of the two ranges matters): the geometric middle of
  the scales that fit, to two significant digits; where none fits (the capture spans more
  than far/near), the one that brings its far end to far.
- Size: frames whose longer side exceeds MAX_SIDE; the model encodes each source frame whole
  and the loader decodes it whole, so memory and time grow with the pixels. The hint is the
  `resize` that keeps the aspect at MAX_SIDE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nrc_data.contract.fields import DEPTH
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader

MAX_SIDE = 512  # px: twice the paper's 256 px frames
SAMPLE = 64  # frames read, evenly spaced over the index
PERCENTILES = (1, 99)  # of the sampled depths: the odd far reading or speck does not set the range


@dataclass(frozen=True)
class Fit:
    """What a dataset is: frames of ``size`` (W, H) (the largest), a depth range (lo, hi) in
    its units and where it came from ("depth" or "near_far"), or None; its world ``scale``."""

    size: tuple[int, int]
    depth: tuple[float, float] | None
    depth_from: str | None
    scale: float


def measure_fit(root: Path, sample: int = SAMPLE) -> Fit:
    """The Fit of the frame dataset at ``root``, from ``sample`` evenly spaced frames."""
    root = Path(root)
    manifest = load_manifest(root, kind="frames")
    table = load_index(root, manifest)
    widths, heights = table.column("width").to_numpy(), table.column("height").to_numpy()
    size = (int(widths.max(initial=0)), int(heights.max(initial=0)))
    picks = np.unique(np.linspace(0, table.num_rows - 1, min(sample, table.num_rows)).round().astype(int))
    depths, bounds = [], []
    with FrameReader(root) as reader:
        for row in table.take(picks).to_pylist():
            frame = reader.frame(row, fields=(DEPTH.name,))
            if frame.depth is not None:
                depths.append(frame.depth[frame.depth > 0])
            if "near_far" in frame.record:
                bounds.append(frame.record["near_far"])
    depth = np.concatenate(depths) if depths else np.zeros(0)
    scale = float(manifest["generator"].get("scale", 1.0))
    if len(depth):
        lo, hi = np.percentile(depth, PERCENTILES)
        return Fit(size, (float(lo), float(hi)), "depth", scale)
    if bounds:
        return Fit(size, (float(min(b[0] for b in bounds)), float(max(b[1] for b in bounds))), "near_far", scale)
    return Fit(size, None, None, scale)


def fit_hints(fit: Fit, near: float, far: float) -> list[str]:
    """A line for a depth range outside [near, far] (the renderer's) and one for frames larger
    than MAX_SIDE, each saying what to pass; none where the dataset fits."""
    return [line for line in (_depth_hint(fit, near, far), _size_hint(fit)) if line]


def _depth_hint(fit: Fit, near: float, far: float) -> str | None:
    if fit.depth is None or (fit.depth[0] >= near and fit.depth[1] <= far):
        return None
    lo, hi = fit.depth
    where = ("the 1st to 99th percentile of the sampled depth maps" if fit.depth_from == "depth"
             else "the sampled frames' near_far")
    said = (f"depths of {lo:.3g} to {hi:.3g} ({where}) lie outside the renderer's near {near:g} to far {far:g} "
            "(nrc-model train's model.render near and far)")
    low, high = fit.scale * near / lo, fit.scale * far / hi  # the world scales that bring each end inside
    if low <= high:
        scale = _two_digits(math.sqrt(low * high), low, high)
        k = scale / fit.scale
        return f"{said}: `scale` {scale:g} brings them to {lo * k:.3g} to {hi * k:.3g}"
    scale = _two_digits(high, 0.0, high)
    k = scale / fit.scale
    return (f"{said}, a wider span than any scale fits in: `scale` {scale:g} brings the far end to {hi * k:.3g} and "
            f"the near end to {lo * k:.3g} (surfaces nearer than {near:g} are lost), or set model.render near and "
            "far in nrc-model train's --config")


def _two_digits(x: float, low: float, high: float) -> float:
    """``x`` to two significant digits, rounded towards the middle of [low, high] where the
    nearest rounding leaves it."""
    digits = 1 - math.floor(math.log10(x))
    for rounded in (round(x, digits), math.floor(x * 10**digits) / 10**digits, math.ceil(x * 10**digits) / 10**digits):
        if low <= rounded <= high:
            return rounded
    return x


def _size_hint(fit: Fit) -> str | None:
    W, H = fit.size
    if max(W, H) <= MAX_SIDE:
        return None
    k = MAX_SIDE / max(W, H)
    return (f"frames of {W}x{H}: the model encodes each source frame whole and the loader decodes it whole, so "
            f"memory and time grow with the pixels; `resize` {round(W * k)}x{round(H * k)} keeps the aspect at "
            f"{MAX_SIDE} px")

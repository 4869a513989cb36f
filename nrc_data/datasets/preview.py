"""``nrc-data preview``: a contact sheet of pairs, to see at a glance whether poses are right.

Each pair shows source, target, and the source warped into the target view through the
target's depth: where poses, intrinsics and depth agree, the warp looks like the target.
Frames without depth show instead a few marked target points and their epipolar lines in the
source (geometry.epipolar): where the poses agree, each point's match lies on its line. Pairs
with normals show the target's too, as colours (they should follow its surfaces). Tiles are
scaled down so that the sheet is at most MAX_WIDTH px wide.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow.compute as pc

from nrc_data.contract.codecs import check_image_name, encode_image_as
from nrc_data.contract.fields import DEPTH, NORMAL, RGB
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame
from nrc_data.geometry.camera import backproject_depth, project_points
from nrc_data.geometry.epipolar import (
    MIN_BASELINE,
    clip_line,
    epipolar_lines,
    epipole,
    fundamental_matrix,
    relative_pose,
    rotation_matches,
)
from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import write_bytes_atomic
from nrc_data.run.typed import check_range

GAP = 4
LABEL_H = 14
MAX_WIDTH = 2000  # px: a sheet of large frames (1920 x 1080 imports) is scaled down to it
MAX_PREVIEW_PAIRS = 1000  # pairs on one sheet: 500 rows of two
# Target points to mark, as shares of (W, H): no two on one line through the centre (a forward
# move's epipolar lines all pass through it).
MARKS = ((0.5, 0.5), (0.2, 0.3), (0.7, 0.2), (0.25, 0.75), (0.8, 0.65))
MARK_COLOURS = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180))  # RGB, one a mark
HEADING_WARP = "source | target | source warped into target by target depth"
HEADING_EPIPOLAR = ("no depth: source with the epipolar lines of the target's marked points | target "
                    "(each point's match lies on its line if the poses are right)")
HEADING_NORMALS = " | the target's normals as colours (n + 1) / 2 (x red, y green, z blue; black: none)"


def normal_colours(normal: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals as (H, W, 3) uint8 colours (n + 1) / 2 x 255, black where none (0)."""
    colours = np.rint((np.asarray(normal) + 1) * 127.5).astype(np.uint8)
    colours[~np.asarray(normal).any(-1)] = 0
    return colours


def warp_source_to_target(src_rgb: np.ndarray, tgt_depth: np.ndarray, K_src, src_c2w, K_tgt, tgt_c2w,
                          step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The source image (H, W, 3) resampled at each target pixel's back-projected point.

    Returns the warped image (H_t, W_t, 3) and its mask (H_t, W_t) of pixels that have depth and
    land inside the source in front of its camera (black elsewhere); with ``step``, of every
    step-th target pixel as ``backproject_depth`` takes them (``tgt_depth[step // 2::step,
    step // 2::step]``'s grid)."""
    depth = tgt_depth[step // 2::step, step // 2::step]
    h, w = depth.shape
    points = backproject_depth(tgt_depth, np.asarray(K_tgt), np.asarray(tgt_c2w), step).reshape(-1, 3)
    uv, z = project_points(points, np.asarray(K_src), np.asarray(src_c2w))
    sh, sw = src_rgb.shape[:2]
    mask = ((depth.ravel() > 0) & (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < sw) & (uv[:, 1] >= 0) & (uv[:, 1] < sh))
    # cv2.remap puts integer coordinates at pixel centres; ours are at +0.5.
    map_x = np.where(mask, uv[:, 0] - 0.5, -1).reshape(h, w).astype(np.float32)
    map_y = np.where(mask, uv[:, 1] - 0.5, -1).reshape(h, w).astype(np.float32)
    warped = cv2.remap(src_rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mask = mask.reshape(h, w)
    warped[~mask] = 0
    return warped, mask


def _pair_rows(root: Path, split: str, n: int) -> list[dict]:
    table = load_index(root, load_manifest(root, kind="pairs"))
    table = table.filter(pc.equal(table.column("split"), split))
    if table.num_rows == 0:
        raise DatasetError(f"{root}: no pairs in split {split!r}")
    return table.slice(0, n).to_pylist()


def wrapped(text: str, width: int, scale: float, gap: str = " ") -> list[str]:
    """``text``'s parts (``gap`` apart) joined onto lines that fit ``width`` px in the sheets'
    font at ``scale``, as OpenCV measures it (a part wider than the width alone on its line)."""
    lines: list[str] = []
    for part in text.split(gap):
        joined = f"{lines[-1]}{gap}{part}" if lines else part
        if lines and cv2.getTextSize(joined, cv2.FONT_HERSHEY_PLAIN, scale, 1)[0][0] <= width - 4:
            lines[-1] = joined
        else:
            lines.append(part)
    return lines


def _label(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` under ``text``, its parts (two spaces apart) wrapped onto as many lines as the
    image's width needs (a small import's tiles are narrower than a pair's label)."""
    lines = wrapped(text, image.shape[1], 0.8, gap="  ")
    bands = [np.full((LABEL_H, image.shape[1], 3), 255, np.uint8) for _ in lines]
    for band, line in zip(bands, lines):
        cv2.putText(band, line, (2, LABEL_H - 4), cv2.FONT_HERSHEY_PLAIN, 0.8, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([*bands, image], 0)


def _scaled(image: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1.0:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_AREA)


def mark_epipolar(src_rgb: np.ndarray, tgt_rgb: np.ndarray, K_src, src_c2w, K_tgt, tgt_c2w,
                  scale: float = 1.0, points: np.ndarray | None = None,
                  matches: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(source, target) (H, W, 3) images scaled by ``scale``, the target with its ``points``
    (at most five, (N, 2) continuous pixels; default MARKS) drawn as crosses and the source
    with each one's epipolar line (or, for a pure rotation, its match) in the same colour (a
    circle where the matches all lie at one point: a pure rotation, or a point straight along
    the baseline): where the poses are right, each marked point's match lies on its line.
    ``matches`` (N, 2), where given (a feature match of each point), are crossed in the source."""
    src, tgt = _scaled(src_rgb, scale).copy(), _scaled(tgt_rgb, scale).copy()
    (th, tw), (sh, sw) = tgt_rgb.shape[:2], src_rgb.shape[:2]
    if points is None:
        points = np.asarray(MARKS) * [tw, th]  # continuous pixel coordinates of the target

    def at(p):  # continuous coordinates to the scaled image's pixel indices (cv2 draws at centres)
        return tuple(int(round(c)) for c in np.asarray(p) * scale - 0.5)

    def circle(p, colour):  # a match's circle, if the source sees it (none behind it or far outside)
        if p is not None and np.isfinite(p).all() and -sw <= p[0] <= 2 * sw and -sh <= p[1] <= 2 * sh:
            cv2.circle(src, at(p), 5, colour, 2, cv2.LINE_AA)

    _, t = relative_pose(tgt_c2w, src_c2w)
    if np.linalg.norm(t) < MIN_BASELINE:
        for colour, match in zip(MARK_COLOURS, rotation_matches(points, K_tgt, tgt_c2w, K_src, src_c2w)):
            circle(match, colour)
    else:
        lines = epipolar_lines(points, fundamental_matrix(K_tgt, tgt_c2w, K_src, src_c2w))
        for colour, line in zip(MARK_COLOURS, lines):
            if np.isnan(line).any():  # the point's ray passes through the source's centre
                circle(epipole(tgt_c2w, K_src, src_c2w), colour)
                continue
            ends = clip_line(line, sw, sh)
            if ends is not None:
                cv2.line(src, at(ends[0]), at(ends[1]), colour, 1, cv2.LINE_AA)
    for colour, point in zip(MARK_COLOURS, points):
        cv2.drawMarker(tgt, at(point), colour, cv2.MARKER_CROSS, 9, 2)
    for colour, match in zip(MARK_COLOURS, [] if matches is None else matches):
        cv2.drawMarker(src, at(match), colour, cv2.MARKER_CROSS, 9, 2)
    return src, tgt


def _tile(reader: FrameReader, row: dict, width: int) -> np.ndarray:
    """One pair's strip (``pair_strip``), labelled with its key and geometry."""
    src, tgt, record = reader.pair(row, fields=(RGB.name, DEPTH.name, NORMAL.name))
    cov = "-" if record["covisibility"] is None else f"{record['covisibility']:.2f}"
    return pair_strip(src, tgt, f"{row['key']}  {record['angle_deg']:.0f}deg  {record['baseline_m']:.2f}m  cov {cov}",
                      width)


def pair_strip(src: Frame, tgt: Frame, label: str, width: int = (MAX_WIDTH - 2 * GAP) // 2,
               points: np.ndarray | None = None, matches: np.ndarray | None = None) -> np.ndarray:
    """Two frames' strip under ``label``, at most ``width`` px wide: source | target | source
    warped into the target (a target with depth), or source with epipolar lines | target with
    their points (``mark_epipolar``'s ``points`` and ``matches``); then the target's normals
    where it has them (``normal_colours``)."""
    cameras = (src.record["K"], src.record["cam2world"], tgt.record["K"], tgt.record["cam2world"])
    columns = (3 if tgt.depth is not None else 2) + (tgt.normal is not None)
    scale = min(1.0, (width - 2 * (columns - 1)) / (src.rgb.shape[1] + tgt.rgb.shape[1] * (columns - 1)))
    if tgt.depth is not None:
        warped, _ = warp_source_to_target(src.rgb, tgt.depth, *cameras)
        images = [_scaled(i, scale) for i in (src.rgb, tgt.rgb, warped)]
    else:
        images = list(mark_epipolar(src.rgb, tgt.rgb, *cameras, scale=scale, points=points, matches=matches))
    if tgt.normal is not None:
        images.append(_scaled(normal_colours(tgt.normal), scale))
    h = max(i.shape[0] for i in images)
    gap = np.full((h, 2, 3), 255, np.uint8)
    parts = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0)), constant_values=255) for i in images]
    strip = np.concatenate([p for i in parts for p in (i, gap)][:-1], 1)
    return _label(strip, label)


def preview(root: Path, out: Path, n: int = 16, split: str = "train", columns: int = 2) -> Path:
    """Draw ``n`` pairs of ``split`` as a contact sheet at most MAX_WIDTH px wide at ``out``,
    encoded by its extension (.png, .jpg, .jpeg)."""
    check_range("n", n, 1, MAX_PREVIEW_PAIRS)
    root, out = Path(root), check_image_name(out)
    manifest = load_manifest(root, kind="pairs")
    tiles = []
    with FrameReader(root) as reader:
        for row in _pair_rows(root, split, n):
            try:
                tiles.append(_tile(reader, row, (MAX_WIDTH - columns * GAP) // columns))
            except DatasetError:
                raise
            except (ValueError, KeyError, TypeError) as e:  # a broken record or image
                raise DatasetError(f"{root / row['shard']}: pair {row['key']}: unreadable ({type(e).__name__}: {e})") from None
    fields = manifest["config"]["fields"]
    heading = (HEADING_WARP if DEPTH.name in fields else HEADING_EPIPOLAR) + (HEADING_NORMALS if NORMAL.name in fields else "")
    return write_sheet(out, tiles, heading, columns)


def write_sheet(out: Path, tiles: list[np.ndarray], heading: str, columns: int = 2) -> Path:
    """``tiles`` in ``columns`` under ``heading``, encoded at ``out`` by its extension."""
    out = check_image_name(out)
    th, tw = max(t.shape[0] for t in tiles), max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * (th + GAP), columns * (tw + GAP), 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = r * (th + GAP), c * (tw + GAP)
        sheet[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
    write_bytes_atomic(out, encode_image_as(out, np.concatenate([text_band(heading, sheet.shape[1]), sheet], 0)))
    return out


def text_band(text: str, width: int) -> np.ndarray:
    """(LABEL_H x lines + 2, width, 3) white band with ``text`` wrapped to ``width`` px."""
    lines = wrapped(text, width, 0.9)
    band = np.full((LABEL_H * len(lines) + 2, width, 3), 255, np.uint8)
    for i, line in enumerate(lines):  # 2 px above the first line: the font's capitals reach 11 px up
        cv2.putText(band, line, (2, LABEL_H * (i + 1) - 2), cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1, cv2.LINE_AA)
    return band

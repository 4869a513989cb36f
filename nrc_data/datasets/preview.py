"""``nrc-data preview``: a contact sheet of pairs, to see at a glance whether poses are right.

Each pair shows source, target, and the source warped into the target view through the
target's depth: where poses, intrinsics and depth agree, the warp looks like the target.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow.compute as pc

from nrc_data.contract.codecs import check_image_name, encode_image_as
from nrc_data.contract.fields import DEPTH, RGB
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.geometry.camera import backproject_depth, project_points
from nrc_data.run.errors import ConfigError, DatasetError
from nrc_data.run.fileio import write_bytes_atomic

GAP = 4
LABEL_H = 14


def warp_source_to_target(src_rgb: np.ndarray, tgt_depth: np.ndarray, K_src, src_c2w, K_tgt, tgt_c2w) -> tuple[np.ndarray, np.ndarray]:
    """The source image (H, W, 3) resampled at each target pixel's back-projected point.

    Returns the warped image (H_t, W_t, 3) and its mask (H_t, W_t) of pixels that have depth and
    land inside the source in front of its camera (black elsewhere)."""
    h, w = tgt_depth.shape
    points = backproject_depth(tgt_depth, np.asarray(K_tgt), np.asarray(tgt_c2w)).reshape(-1, 3)
    uv, z = project_points(points, np.asarray(K_src), np.asarray(src_c2w))
    sh, sw = src_rgb.shape[:2]
    mask = ((tgt_depth.ravel() > 0) & (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < sw) & (uv[:, 1] >= 0) & (uv[:, 1] < sh))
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


def _label(image: np.ndarray, text: str) -> np.ndarray:
    band = np.full((LABEL_H, image.shape[1], 3), 255, np.uint8)
    cv2.putText(band, text, (2, LABEL_H - 4), cv2.FONT_HERSHEY_PLAIN, 0.8, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, image], 0)


def _tile(reader: FrameReader, row: dict) -> np.ndarray:
    """One pair's strip: source | target | source warped into the target, with its label."""
    src, tgt, record = reader.pair(row, fields=(RGB.name, DEPTH.name))
    if tgt.depth is not None:
        warped, _ = warp_source_to_target(src.rgb, tgt.depth, src.record["K"], src.record["cam2world"],
                                          tgt.record["K"], tgt.record["cam2world"])
    else:
        warped = np.zeros_like(tgt.rgb)
    h = max(src.rgb.shape[0], tgt.rgb.shape[0])
    gap = np.full((h, 2, 3), 255, np.uint8)
    strip = np.concatenate([src.rgb, gap, tgt.rgb, gap, warped], 1)
    cov = "-" if record["covisibility"] is None else f"{record['covisibility']:.2f}"
    return _label(strip, f"{row['key']}  {record['angle_deg']:.0f}deg  {record['baseline_m']:.2f}m  cov {cov}")


def preview(root: Path, out: Path, n: int = 16, split: str = "train", columns: int = 2) -> Path:
    """Draw ``n`` pairs of ``split`` as a contact sheet at ``out``, encoded by its extension
    (.png, .jpg, .jpeg)."""
    if n < 1:
        raise ConfigError("n", f"must be at least 1, got {n}")
    root, out = Path(root), check_image_name(out)
    load_manifest(root, kind="pairs")
    tiles = []
    with FrameReader(root) as reader:
        for row in _pair_rows(root, split, n):
            try:
                tiles.append(_tile(reader, row))
            except DatasetError:
                raise
            except (ValueError, KeyError, TypeError) as e:  # a broken record or image
                raise DatasetError(f"{root / row['shard']}: pair {row['key']}: unreadable ({type(e).__name__}: {e})") from None
    th, tw = max(t.shape[0] for t in tiles), max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // columns)
    sheet = np.full((LABEL_H + rows * (th + GAP), columns * (tw + GAP), 3), 255, np.uint8)
    cv2.putText(sheet, "source | target | source warped into target by target depth", (2, LABEL_H - 4),
                cv2.FONT_HERSHEY_PLAIN, 0.9, (0, 0, 0), 1, cv2.LINE_AA)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = LABEL_H + r * (th + GAP), c * (tw + GAP)
        sheet[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
    write_bytes_atomic(out, encode_image_as(out, sheet))
    return out

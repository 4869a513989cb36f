"""``nrc-data preview --cameras``: where the cameras of a scene are and where they look.

Every camera of one scene as its centre and viewing direction (camera +z), in two views
along the principal axes of the centres, so that the picture needs no up axis (imported
worlds keep their own): a plan, on the plane of the two largest axes, and a side view, on the
largest axis and the least (the plane's normal). A pair dataset's pairs are drawn as lines
between their two centres. A flipped axis convention shows as views looking away from what
they surround (in the plan), or, for cameras on a plane looking out of it (a forward-facing
capture), as arrows pointing the other way across it (in the side view); a scale error shows
as pairs spanning the scene, a broken trajectory as a jump.

DATA is a pair dataset (the cameras of the frames its pairs use, from the pair records, and
the pairs) or a frame dataset (every frame's camera, from its index; no pairs).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow.compute as pc

from nrc_data.contract.codecs import check_image_name, encode_image_as
from nrc_data.contract.fields import parse_frame_key
from nrc_data.contract.manifest import load_index, load_manifest, refuse_unposed
from nrc_data.contract.reader import FrameReader
from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import write_bytes_atomic

from .preview import text_band

SIZE, MARGIN, GAP = 800, 40, 8  # px: each view's side, the border kept clear, between the views
ARROW = 0.04  # a viewing direction's length, as a share of the centres' extent
VIDEO_COLOURS = ((230, 25, 75), (0, 130, 200), (60, 180, 75), (245, 130, 48), (145, 30, 180), (70, 200, 200))
PAIR_COLOUR = (190, 190, 190)
VIEWS = (("plan", (0, 1)), ("side", (0, 2)))  # each view's (right, up) principal axes


def principal_axes(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean (3,), axes (3, 3), shares (3,)) of (N, 3) camera centres: their mean, their
    principal axes, largest first (unit rows, each signed so that its largest component is
    positive), and each axis's share of the spread (variance). From the 3 x 3 covariance: the
    memory of N centres, not of N x N. Centres that do not spread (one camera, a pure
    rotation) give the world's x, y and z axes."""
    mean = centres.mean(0)
    d = centres - mean
    variances, vectors = np.linalg.eigh(d.T @ d)  # ascending
    if variances[-1] <= 1e-12 * max(1.0, float(np.abs(centres).max())) ** 2:
        return mean, np.eye(3), np.zeros(3)
    axes = vectors[:, ::-1].T
    axes *= np.sign(axes[np.arange(3), np.abs(axes).argmax(1)])[:, None]
    variances = np.clip(variances[::-1], 0.0, None)  # rounding leaves a flat spread's least one at -1e-17
    return mean, axes, variances / variances.sum()


def project_cameras(cam2world: np.ndarray, view: tuple[int, int] = (0, 1)) -> tuple[np.ndarray, np.ndarray,
                                                                                    np.ndarray, np.ndarray]:
    """(centres (N, 2), directions (N, 2), axes (3, 3), shares (3,)): (N, 4, 4) cameras'
    centres and unit viewing directions on the plane of the principal axes ``view`` of their
    centres ((0, 1): the plan; a direction across the plane is short)."""
    centres, forward = cam2world[:, :3, 3], cam2world[:, :3, 2]
    mean, axes, shares = principal_axes(centres)
    forward = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    plane = axes[list(view)]
    return (centres - mean) @ plane.T, forward @ plane.T, axes, shares


def scene_cameras(root: Path, scene: int | None) -> tuple[int, list[str], np.ndarray, np.ndarray,
                                                         list[tuple[int, int]]]:
    """(scene, frame keys, videos (N,), cam2world (N, 4, 4), pairs as (source, target)
    positions) of ``scene`` (default: the lowest) of the dataset at ``root``."""
    manifest = load_manifest(root)
    refuse_unposed(root, manifest, "--cameras draws where the cameras are")
    table = load_index(root, manifest)
    scenes = sorted(set(table.column("scene").to_pylist()))
    if not scenes or (scene is not None and scene not in scenes):
        raise DatasetError(f"{root}: no frames of scene {scene}" if scenes else f"{root}: no frames")
    scene = scenes[0] if scene is None else scene
    rows = table.filter(pc.equal(table.column("scene"), scene)).to_pylist()
    if manifest["kind"] == "frames":
        poses = np.array([r["cam2world"] for r in rows], np.float64).reshape(-1, 4, 4)
        return scene, [r["key"] for r in rows], np.array([r["video"] for r in rows]), poses, []
    cameras: dict[str, np.ndarray] = {}  # frame key -> cam2world, from the pair records
    pairs = []
    with FrameReader(root) as reader:
        for row in rows:
            record = reader.record(row, "pair")
            for side in ("src", "tgt"):
                cameras.setdefault(record[f"{side}_key"], np.array(record[f"{side}_cam2world"], np.float64))
            pairs.append((record["src_key"], record["tgt_key"]))
    keys = sorted(cameras)
    position = {k: i for i, k in enumerate(keys)}
    videos = np.array([parse_frame_key(k)[1] for k in keys])
    return scene, keys, videos, np.stack([cameras[k] for k in keys]), [(position[a], position[b]) for a, b in pairs]


def draw_cameras(root: Path, out: Path, scene: int | None = None) -> Path:
    """The cameras picture of ``scene`` (default: the lowest) of the dataset at ``root`` at
    ``out`` (.png, .jpg, .jpeg): centres as dots and viewing directions as arrows, coloured by
    video, pairs as grey lines, in the plan and the side view (VIEWS), both at one scale."""
    root, out = Path(root), check_image_name(out)
    scene, keys, videos, poses, pairs = scene_cameras(root, scene)
    plan = project_cameras(poses)[0]
    extent = float(np.ptp(plan, 0).max()) if len(plan) > 1 else 0.0
    extent = extent if extent > 0 else 1.0  # one place (a pure rotation): directions alone
    panels = []
    for name, view in VIEWS:
        xy, direction, axes, shares = project_cameras(poses, view)
        image = draw_view(xy, direction, videos, pairs, extent)
        heading = (f"{name}: right world {_vector(axes[view[0]])} ({shares[view[0]]:.0%} of the spread), "
                   f"up world {_vector(axes[view[1]])} ({shares[view[1]]:.0%})")
        panels.append(np.concatenate([text_band(heading, SIZE), image], 0))
    height = max(p.shape[0] for p in panels)
    panels = [np.pad(p, ((height - p.shape[0], 0), (0, 0), (0, 0)), constant_values=255) for p in panels]
    gap = np.full((height, GAP, 3), 255, np.uint8)
    sheet = np.concatenate([panels[0], gap, panels[1]], 1)
    caption = (f"scene {scene}: {len(keys)} cameras, {len(pairs)} pairs. Dots: centres; arrows: viewing "
               f"directions (camera +z), coloured by video; grey: pairs. Views along the centres' principal "
               f"axes, at one scale: {extent:.3g} world units across.")
    write_bytes_atomic(out, encode_image_as(out, np.concatenate([text_band(caption, sheet.shape[1]), sheet], 0)))
    return out


def draw_view(xy: np.ndarray, direction: np.ndarray, videos: np.ndarray, pairs: list[tuple[int, int]],
              extent: float) -> np.ndarray:
    """(SIZE, SIZE, 3) one view: (N, 2) centres and (N, 2) directions, a square of side
    ``extent`` world units about the centres' middle, the second axis pointing up."""
    middle = (xy.min(0) + xy.max(0)) / 2
    to_px = (SIZE - 2 * MARGIN) / extent

    def at(p):
        return int(round(SIZE / 2 + (p[0] - middle[0]) * to_px)), int(round(SIZE / 2 - (p[1] - middle[1]) * to_px))

    image = np.full((SIZE, SIZE, 3), 255, np.uint8)
    for a, b in pairs:
        cv2.line(image, at(xy[a]), at(xy[b]), PAIR_COLOUR, 1, cv2.LINE_AA)
    for p, d, v in zip(xy, direction, videos):
        colour = VIDEO_COLOURS[int(v) % len(VIDEO_COLOURS)]
        cv2.arrowedLine(image, at(p), at(p + d * ARROW * extent), colour, 1, cv2.LINE_AA, tipLength=0.3)
        cv2.circle(image, at(p), 3, colour, -1, cv2.LINE_AA)
    return image


def _vector(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{round(float(c), 2) + 0.0:+.2f}" for c in v) + ")"  # + 0.0: no -0.00

"""IDR / NeuS captures (DTU, BlendedMVS): ``cameras_sphere.npz`` (or IDR's ``cameras.npz``) with
``image/`` (or ``images/``) and an optional ``mask/``; the capture is one video.

The npz holds per image i ``world_mat_i`` (4x4, or 3x4: K [R | t] of the source world, up to
scale) and ``scale_mat_i`` (4x4, a scale and translation taking the unit sphere to the
object's bounding sphere in the source world).

Transforms applied, and none other:

- world: P = (world_mat @ scale_mat)[:3, :4] projects IDR's *normalised* coordinates, in
  which the object lies inside the unit sphere; the views live in that world (the format's
  own normalisation). ``X_source = scale_mat @ X_view``: :class:`IDRCapture` keeps the
  scale_mats for going back.
- pose: as IDR's ``load_K_Rt_from_P`` (also NeuS ``models/dataset.py``):
  ``K, R, c = cv2.decomposeProjectionMatrix(P)``, ``K /= K[2, 2]``, cam2world rotation
  ``R^T``, centre ``c[:3] / c[3]``; in float64 (NeuS casts to float32 first). When the
  decomposition returns both focal lengths negative (P given with a negative overall scale),
  K and R are multiplied by diag(-1, -1, 1): the same camera, focal lengths positive.
- pixels: IDR and NeuS cast rays through integer pixel coordinates (NeuS
  ``gen_random_rays_at``: ``p = [pixels_x, pixels_y, 1]``, ``intrinsics_inv @ p``), i.e.
  pixel u's centre is at u: the contract's cx = cx_idr + 0.5, cy = cy_idr + 0.5.
- skew: dropped when it moves no pixel of the image by more than SKEW_TOL_PX = 0.01 px
  (``|skew| * max(cy, H - cy) / fy``), refused beyond.

Refused: non-finite values, a non-invertible P (condition number of its left 3x3 above
1e12), a mirrored camera (one focal length negative, or the unit sphere's centre behind the
camera, which is what a mirrored P decomposes into), a missing key, counts of cameras and
images that differ. Images (and masks) are matched to indices by position among IDR's glob
(png, jpg, JPEG, JPG), in the order ``frame_order`` names: natural (world_mat_i for the i-th
image by the number in its name: DTU's ``000000.png``, or ``0.png`` renamed from it) or sorted
(as IDR's and NeuS's loaders list them); without it, refused where the two orders differ
(names not zero-padded; see ``order``). A mask's foreground (values above 127) becomes
instance 1, of class "Foreground".
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nrc_data.sources.imports import IngestError, IngestOptions

from .checks import finite, image_size, pinhole, pose_from_rt
from .order import in_camera_order
from .views import CameraView, VideoListing

CAPTURE = "an IDR/NeuS capture (cameras_sphere.npz and image/)"
OPTIONS = ("frame_order",)
TOOLS = "IDR's and NeuS's loaders"  # that list the images in sorted order
FOREGROUND = "Foreground"  # the class of a mask's instance 1

SKEW_TOL_PX = 0.01
MAX_CONDITION = 1e12
IMAGE_SUFFIXES = (".png", ".jpg", ".JPEG", ".JPG")  # IDR's utils.glob_imgs


@dataclass
class IDRCapture:
    """The views (in the normalised world), scale_mats (N, 4, 4) and the npz read."""

    views: list[CameraView]
    scale_mats: np.ndarray
    cameras_file: Path


def videos_of(path: Path) -> list[Path] | None:
    return [path] if (path / "cameras_sphere.npz").is_file() or (path / "cameras.npz").is_file() else None


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    capture = read_idr(path, order=options.frame_order)
    scale_mat = capture.scale_mats[0]
    if np.abs(capture.scale_mats - scale_mat).max() > 1e-9 * max(1.0, np.abs(scale_mat).max()):
        i = int(np.argmax(np.abs(capture.scale_mats - scale_mat).reshape(len(capture.views), -1).max(axis=1)))
        raise IngestError(f"{capture.cameras_file}: scale_mat_{i} differs from scale_mat_0: the views would lie in "
                          "different worlds")
    masked = capture.views[0].mask is not None
    return VideoListing(capture.views, classes={1: FOREGROUND} if masked else None, to_source=scale_mat,
                        notes=["each IDR scene's world is its normalised one (the object inside the unit sphere); the "
                               "manifest's sources.<scene>.to_source (its scale_mat) maps it back"])


def read_idr(root: Path, cameras: str | None = None, order: str | None = None) -> IDRCapture:
    """Read the IDR/NeuS capture at ``root``; ``cameras`` names the npz (default:
    cameras_sphere.npz, else cameras.npz), ``order`` the order its cameras follow ("natural",
    "sorted"; None: the two must be the same)."""
    root = Path(root)
    path = _locate(root, cameras)
    image_dir = _image_dir(root)
    images = _list(image_dir)
    if not images:
        raise IngestError(f"{image_dir}: no images (*.png, *.jpg)")
    masks = _list(root / "mask") if (root / "mask").is_dir() else None
    if masks is not None and len(masks) != len(images):
        raise IngestError(f"{root / 'mask'}: {len(masks)} masks but {len(images)} images")
    arrays = _load_npz(path)
    count = len([k for k in arrays if re.fullmatch(r"world_mat_\d+", k)])
    if count != len(images):
        raise IngestError(f"{path}: {count} world_mat entries but {len(images)} images in {image_dir}")
    images = in_camera_order(images, root, order, f"{path.name}'s world_mat_i are matched to the images", TOOLS)
    if masks is not None:
        masks = in_camera_order(masks, root, order, "the masks are matched to the images", TOOLS)
    views, scale_mats = [], []
    for i, image in enumerate(images):
        where = f"{path} camera {i} ({image.name})"
        world_mat, scale_mat = _matrices(arrays, i, path)
        K, (pose, deviation) = decompose(world_mat @ scale_mat, where)
        W, H = image_size(image)
        K = _contract_K(K, (W, H), where)
        mask = masks[i] if masks is not None else None
        views.append(CameraView(image.name, where, image, K, pose, W, H, deviation, mask=mask))
        scale_mats.append(scale_mat)
    return IDRCapture(views, np.stack(scale_mats), path)


def _locate(root: Path, cameras: str | None) -> Path:
    names = [cameras] if cameras else ["cameras_sphere.npz", "cameras.npz"]
    for name in names:
        if (root / name).is_file():
            return root / name
    raise IngestError(f"{root / names[0]}: missing")


def _image_dir(root: Path) -> Path:
    for name in ("image", "images"):
        if (root / name).is_dir():
            return root / name
    raise IngestError(f"{root / 'image'}: image folder missing (neither image/ nor images/)")


def _list(folder: Path) -> list[Path]:
    """The files IDR's glob takes, in no order."""
    return [p for p in folder.iterdir() if p.suffix in IMAGE_SUFFIXES and p.is_file()]


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    if not zipfile.is_zipfile(path):
        raise IngestError(f"{path}: not an .npz (zip) archive")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise IngestError(f"{path}: not a readable .npz archive ({e})") from None


def _matrices(arrays: dict[str, np.ndarray], i: int, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """world_mat_i padded to 4x4 and scale_mat_i, both finite float64."""
    out = []
    for key, shapes in ((f"world_mat_{i}", ((4, 4), (3, 4))), (f"scale_mat_{i}", ((4, 4),))):
        if key not in arrays:
            raise IngestError(f"{path}: no {key} (IDR/NeuS need world_mat_i and scale_mat_i per image)")
        if arrays[key].shape not in shapes or not np.issubdtype(arrays[key].dtype, np.number):
            raise IngestError(f"{path}: {key} must be a {' or '.join('x'.join(map(str, s)) for s in shapes)} "
                              f"matrix of numbers, got shape {arrays[key].shape}")
        matrix = finite(arrays[key], f"{path} {key}", "the matrix")
        if matrix.shape == (3, 4):
            matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
        out.append(matrix)
    return out[0], out[1]


def decompose(P: np.ndarray, where: str) -> tuple[np.ndarray, tuple[np.ndarray, float]]:
    """IDR's K (3, 3; pixel centres at integers, skew kept) and (cam2world (4, 4), its
    rotation's deviation) of P (3x4 or 4x4), as load_K_Rt_from_P computes them."""
    P = np.ascontiguousarray(P[:3, :4], dtype=np.float64)
    condition = np.linalg.cond(P[:, :3])
    if not np.isfinite(condition) or condition > MAX_CONDITION:
        raise IngestError(f"{where}: world_mat @ scale_mat is not invertible (its left 3x3 has "
                          f"condition number {condition:.3g})")
    K, R, centre = cv2.decomposeProjectionMatrix(P)[:3]
    K = K / K[2, 2]
    if K[0, 0] < 0 and K[1, 1] < 0:  # P given with a negative scale: the same camera
        flip = np.diag([-1.0, -1.0, 1.0])
        K, R = K @ flip, flip @ R
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise IngestError(f"{where}: the projection is mirrored (focal lengths {K[0, 0]:g}, {K[1, 1]:g})")
    pose, deviation = pose_from_rt(R.T, centre[:3, 0] / centre[3, 0], where)
    # P fixes a camera only up to which side is its front: a mirrored P decomposes into one
    # facing away. IDR's cameras look at the object, i.e. at the unit sphere's centre.
    if pose[:3, 2] @ -pose[:3, 3] <= 0:
        raise IngestError(f"{where}: the unit sphere's centre lies behind the camera (a mirrored world_mat?)")
    return K, (pose, deviation)


def _contract_K(K: np.ndarray, size: tuple[int, int], where: str) -> np.ndarray:
    """IDR's K to the contract's: skew dropped (within SKEW_TOL_PX), centres + 0.5."""
    height = size[1]
    fx, skew, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    # A skew s moves pixel row v by s * (v - cy) / fy; the worst row is the farthest from cy.
    shift = abs(skew) * max(abs(cy), abs(height - cy)) / fy
    if shift > SKEW_TOL_PX:
        raise IngestError(f"{where}: the intrinsics have a skew of {skew:g} (moves pixels by up to "
                          f"{shift:.3g} px; at most {SKEW_TOL_PX} px can be dropped)")
    return pinhole(fx, fy, cx + 0.5, cy + 0.5, where, size)

"""A view's pixels: its image, depth and labels decoded whole, checked against its camera and
brought onto its pinhole grid, in the world the options scale. What every format's frames go
through, in one scene's job; each transform applied is counted in the scene's report.

In order: the image, upright by its EXIF orientation, must be the size its camera was given
(else refused: the intrinsics would describe another grid); a colour image on another
camera's grid is resampled onto the view's (ScanNet); distortion is undone to the same
pinhole K, refused where more than MAX_UNSEEN of the image would have no source pixel (a wild
k1 makes an all-black image); depth is the file's values times ``depth_scale`` times the
world ``scale``, with 0 and the ``depth_invalid`` values as no depth (counted); a foreground
mask becomes instance 1, a label map its ids with the video's classes; the camera centre and
near/far are multiplied by ``scale``.
"""

from __future__ import annotations

import cv2
import numpy as np

from nrc_data.sources.imports import (
    BadImage,
    ImportReport,
    IngestError,
    IngestOptions,
    SourceFrame,
    scaled_intrinsics,
)

from .checks import shift_centres
from .images import read_colour, read_map
from .views import CameraView, Distortion

MAX_UNSEEN = 0.5  # of an image left without source pixels by undistortion: beyond it, refused


def read_view(view: CameraView, options: IngestOptions, report: ImportReport,
              instances: dict[int, dict] | None = None) -> SourceFrame | None:
    """The frame of ``view``; None where a file does not decode and ``options.skip_bad`` says
    to skip (and count) such frames. ``instances``: what the record says of each instance id
    of its mask or label map ({"class_id", "class_name"}; a mask's foreground is id 1)."""
    try:
        return _read(view, options, report, instances or {})
    except BadImage as e:
        if not options.skip_bad:
            raise IngestError(f"{e} (pass `skip_bad` to skip such frames)") from None
        report.bad.add(str(e))
        return None


def _read(view: CameraView, options: IngestOptions, report: ImportReport, known: dict[int, dict]) -> SourceFrame:
    rgb = _upright_image(view, report)
    if view.image_K is not None:
        rgb = resample_to_grid(rgb, view.image_K, view.K, (view.width, view.height))
        report.resampled += 1
    depth = inst = instances = None
    if view.depth is not None:
        depth = _depth(view, options, report)
    if view.mask is not None:
        inst = (read_map(view.mask, view.where, "mask") > 127).astype(np.uint16)  # foreground: instance 1
    elif view.labels is not None:
        inst = read_map(view.labels, view.where, "label")
        if inst.dtype not in (np.uint8, np.uint16):
            raise BadImage(f"{view.where}: {view.labels} holds {inst.dtype} values; instance ids are 8 or 16 bit")
        inst = inst.astype(np.uint16)
    if inst is not None:
        instances = _instances(view, inst, known)
    if view.distortion is not None:
        rgb, unseen = undistort_to_pinhole(rgb, view.K, view.distortion)
        if unseen > MAX_UNSEEN:
            raise IngestError(f"{view.where}: undistortion leaves {100 * unseen:.0f}% of the image without source "
                              f"pixels (at most {100 * MAX_UNSEEN:.0f}%): are the distortion coefficients "
                              f"{view.distortion.coeffs.tolist()} right?")
        depth, inst = (None if m is None else undistort_to_pinhole(m, _on_grid_of(view.K, rgb, m), view.distortion,
                                                                   cv2.INTER_NEAREST)[0] for m in (depth, inst))
        report.undistorted += 1
        report.largest_unseen = max(report.largest_unseen, unseen)
    report.pose(view.deviation, view.where)
    pose = view.cam2world.copy()
    pose[:3, 3] *= options.scale
    near_far = None if view.near_far is None else tuple(options.scale * v for v in view.near_far)
    return SourceFrame(view.where, rgb, depth, view.K.copy(), pose, inst, instances, view.name, near_far)


def _on_grid_of(K: np.ndarray, image: np.ndarray, m: np.ndarray) -> np.ndarray:
    """K of ``image``'s camera on the grid of the map ``m`` (a depth map at another resolution)."""
    return scaled_intrinsics(K, m.shape[1] / image.shape[1], m.shape[0] / image.shape[0])


def _upright_image(view: CameraView, report: ImportReport) -> np.ndarray:
    rgb, orientation = read_colour(view.image, view.where)
    expected = view.image_size if view.image_K is not None else (view.width, view.height)
    got = (rgb.shape[1], rgb.shape[0])
    if got != tuple(expected):
        turned = f" once turned upright by its EXIF orientation {orientation}" if orientation != 1 else ""
        raise IngestError(f"{view.where}: {view.image} is {got[0]}x{got[1]}{turned}, but its camera is "
                          f"{expected[0]}x{expected[1]}: the intrinsics must describe the image as it is shown")
    report.oriented += orientation != 1
    return rgb


def _depth(view: CameraView, options: IngestOptions, report: ImportReport) -> np.ndarray:
    """(H, W) float32 metres in the scaled world, 0 = no depth. A scale too large for float32
    gives inf (no depth after the range check) without numpy's warnings."""
    raw = read_map(view.depth, view.where, "depth")
    invalid = np.isin(raw, options.depth_invalid) if options.depth_invalid else np.zeros(raw.shape, bool)
    if invalid.any():
        report.depth_invalid += int(invalid.sum())
        report.depth_invalid_frames += 1
    with np.errstate(over="ignore", invalid="ignore"):
        metres = raw.astype(np.float32) * np.float32(view.depth_scale * options.scale)
    metres[invalid] = 0.0
    return metres


def _instances(view: CameraView, inst: np.ndarray, known: dict[int, dict]) -> dict:
    """The record's instances of the ids in ``inst``; IngestError for an id ``known`` lacks."""
    instances = {}
    for i in np.unique(inst).tolist():
        if i:
            if i not in known:
                raise IngestError(f"{view.where}: instance id {i} of {(view.labels or view.mask).name} is not in "
                                  "its scene's classes.json")
            instances[str(i)] = known[i]
    return instances


def undistort_to_pinhole(image: np.ndarray, K: np.ndarray, distortion: Distortion | np.ndarray,
                         interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, float]:
    """The image a distortion-free camera with the same ``K`` (contract pixels) would take.

    ``image`` (H, W) or (H, W, C), any dtype ``cv2.remap`` takes; ``distortion`` a Distortion
    (OpenCV's standard or fisheye model), or the standard model's coefficients; bilinear by
    default (nearest for depth and ids, never blended). Returns the image (same shape and dtype; pixels without
    a source are 0) and the share of such pixels, whose ray falls outside the source image.
    """
    h, w = image.shape[:2]
    if not isinstance(distortion, Distortion):
        distortion = Distortion("OPENCV", np.asarray(distortion, np.float64))
    K_cv = shift_centres(K, -0.5)  # OpenCV puts pixel centres at integers
    if distortion.fisheye:
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K_cv, distortion.coeffs, np.eye(3), K_cv, (w, h),
                                                           cv2.CV_32FC1)
    else:
        map_x, map_y = cv2.initUndistortRectifyMap(K_cv, distortion.coeffs, None, K_cv, (w, h), cv2.CV_32FC1)
    # In OpenCV pixels the source image covers [-0.5, w - 0.5) x [-0.5, h - 0.5).
    inside = (np.isfinite(map_x) & np.isfinite(map_y) & (map_x >= -0.5) & (map_x < w - 0.5)
              & (map_y >= -0.5) & (map_y < h - 0.5))
    map_x[~inside] = 0  # keep remap away from huge or infinite coordinates
    map_y[~inside] = 0
    out = cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_REPLICATE)
    out[~inside] = 0
    return out, float(1.0 - inside.mean())


def resample_to_grid(image: np.ndarray, K_image: np.ndarray, K_grid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` (H_i, W_i[, C]) of a camera ``K_image`` resampled, bilinear, onto the grid of a
    camera ``K_grid`` of ``size`` (W, H) with the same centre and rotation: output (H, W[, C]),
    same dtype, 0 where that camera sees beyond the image.

    Both K in the contract's pixels. A grid pixel's ray meets the image at ``K_image K_grid^-1
    (u, v, 1)``; the homography is built in OpenCV's pixels (centres at integers, what
    warpPerspective indexes), i.e. from both K shifted by -0.5. No low-pass filter: ScanNet's
    ~2x downsampling aliases fine texture somewhat.
    """
    H = shift_centres(K_image, -0.5) @ np.linalg.inv(shift_centres(K_grid, -0.5))
    return cv2.warpPerspective(image, H, (int(size[0]), int(size[1])), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)

"""COLMAP's camera models (src/colmap/sensor/models.h; pycolmap.CameraModelId) and what each
becomes in the contract: a pinhole K and the distortion still in the image, as OpenCV's
coefficients.

Every model COLMAP writes is known here by its id, name and parameters (so that a model file
naming any of them reads through); those that ``pixels.undistort_to_pinhole`` can bring onto
a pinhole grid are imported, the others refused where an image uses one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nrc_data.sources.imports import IngestError

from .checks import MAX_DISTORTION, finite, number, pinhole
from .views import Distortion


@dataclass(frozen=True)
class Camera:
    """One cameras.* entry: ``params`` as COLMAP orders them for ``model``."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class CameraModel:
    """A COLMAP camera model: its id in binary files, its name in text files, its parameters'
    names in COLMAP's order; ``lens`` the OpenCV model that undoes its distortion, ``coeffs``
    the names of that model's coefficients (a name the model lacks is 0; COLMAP's single
    ``k`` is k1): "pinhole" (OpenCV's standard model: (k1, k2, p1, p2, k3[, k4, k5, k6])),
    "fisheye" (cv2.fisheye's equidistant model: (k1, k2, k3, k4) on the angle theta), or None
    where OpenCV has no model for it (refused)."""

    model_id: int
    name: str
    params: tuple[str, ...]
    lens: str | None = None
    coeffs: tuple[str, ...] = ()


# COLMAP's distortion formulas (src/colmap/sensor/models/*.h) are OpenCV's: the pinhole models
# distort the normalised point (u, v) = (x/z, y/z) by OpenCV's standard polynomial (FULL_OPENCV
# its rational one), the fisheye ones the point (theta/r) (u, v), theta = atan(r), r = |(u, v)|,
# by the polynomial of cv2.fisheye (theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8)).
_OPENCV = ("k1", "k2", "p1", "p2", "k3")
_RATIONAL = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_FISHEYE = ("k1", "k2", "k3", "k4")
MODELS = [CameraModel(*m) for m in (
    (0, "SIMPLE_PINHOLE", ("f", "cx", "cy"), "pinhole", _OPENCV),
    (1, "PINHOLE", ("fx", "fy", "cx", "cy"), "pinhole", _OPENCV),
    (2, "SIMPLE_RADIAL", ("f", "cx", "cy", "k"), "pinhole", _OPENCV),
    (3, "RADIAL", ("f", "cx", "cy", "k1", "k2"), "pinhole", _OPENCV),
    (4, "OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), "pinhole", _OPENCV),
    (5, "OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"), "fisheye", _FISHEYE),
    (6, "FULL_OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), "pinhole", _RATIONAL),
    (7, "FOV", ("fx", "fy", "cx", "cy", "omega")),  # the arctan model of Devernay and Faugeras
    (8, "SIMPLE_RADIAL_FISHEYE", ("f", "cx", "cy", "k"), "fisheye", _FISHEYE),
    (9, "RADIAL_FISHEYE", ("f", "cx", "cy", "k1", "k2"), "fisheye", _FISHEYE),
    (10, "THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1",
                                        "s0", "s1", "s2", "s3")),
    (12, "SIMPLE_DIVISION", ("f", "cx", "cy", "k")),
    (13, "DIVISION", ("fx", "fy", "cx", "cy", "k")),
    (14, "SIMPLE_FISHEYE", ("f", "cx", "cy"), "fisheye", _FISHEYE),
    (15, "FISHEYE", ("fx", "fy", "cx", "cy"), "fisheye", _FISHEYE),
    (16, "EUCM", ("fx", "fy", "cx", "cy", "alpha", "beta")),
    (17, "EQUIRECTANGULAR", ("w", "h")),
)]
BY_ID = {m.model_id: m for m in MODELS}
BY_NAME = {m.name: m for m in MODELS}
IMPORTED = [m.name for m in MODELS if m.lens is not None]


def camera_intrinsics(camera: Camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    """``intrinsics`` of the camera an image (``where``) uses; IngestError for a model not imported."""
    if BY_NAME[camera.model].lens is None:
        raise IngestError(f"{where}: its camera {camera.camera_id} is a {camera.model}, which is not supported "
                          f"(OpenCV has no model to undistort it; imported: {', '.join(IMPORTED)})")
    return intrinsics(camera, where)


def intrinsics(camera: Camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    """K (3, 3) in the contract's pixels (= COLMAP's) and the distortion still in the image of
    a camera of an imported model: None for a pinhole lens whose coefficients are all 0; a
    fisheye lens always has one (its projection is not a pinhole's even without them). The
    image undistorted keeps K: a fisheye's field of view beyond it is cut off."""
    model = BY_NAME[camera.model]
    p = dict(zip(model.params, finite(camera.params, where, "params")))
    fx, fy = (p["f"], p["f"]) if "f" in p else (p["fx"], p["fy"])
    K = pinhole(fx, fy, p["cx"], p["cy"], where, (camera.width, camera.height))
    p.setdefault("k1", p.get("k", 0.0))  # one radial coefficient: k
    coeffs = np.array([number(p.get(name, 0.0), where, "a distortion parameter", -MAX_DISTORTION, MAX_DISTORTION)
                       for name in model.coeffs])
    fisheye = model.lens == "fisheye"
    return K, (Distortion(model.name, coeffs, fisheye) if fisheye or coeffs.any() else None)

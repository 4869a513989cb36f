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
    names in COLMAP's order; ``lens`` how OpenCV undoes its distortion: "pinhole" (OpenCV's
    standard model, ``coeffs`` its (k1, k2, p1, p2, k3) coefficients), or None where OpenCV
    has no model for it (refused)."""

    model_id: int
    name: str
    params: tuple[str, ...]
    lens: str | None = None
    coeffs: tuple[str, ...] = ()


_OPENCV = ("k1", "k2", "p1", "p2", "k3")
MODELS = [CameraModel(*m) for m in (
    (0, "SIMPLE_PINHOLE", ("f", "cx", "cy"), "pinhole", _OPENCV),
    (1, "PINHOLE", ("fx", "fy", "cx", "cy"), "pinhole", _OPENCV),
    (2, "SIMPLE_RADIAL", ("f", "cx", "cy", "k"), "pinhole", _OPENCV),
    (3, "RADIAL", ("f", "cx", "cy", "k1", "k2"), "pinhole", _OPENCV),
    (4, "OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), "pinhole", _OPENCV),
    (5, "OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    (6, "FULL_OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    (7, "FOV", ("fx", "fy", "cx", "cy", "omega")),
    (8, "SIMPLE_RADIAL_FISHEYE", ("f", "cx", "cy", "k")),
    (9, "RADIAL_FISHEYE", ("f", "cx", "cy", "k1", "k2")),
    (10, "THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
)]
BY_ID = {m.model_id: m for m in MODELS}
BY_NAME = {m.name: m for m in MODELS}
IMPORTED = [m.name for m in MODELS if m.lens is not None]
UNKNOWN_MODELS = {11: "RAD_TAN_THIN_PRISM_FISHEYE"}  # named in the refusal; their params are not read here


def camera_intrinsics(camera: Camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    """``intrinsics`` of the camera an image (``where``) uses; IngestError for a model not imported."""
    if BY_NAME[camera.model].lens is None:
        raise IngestError(f"{where}: its camera {camera.camera_id} is a {camera.model}, which is not supported "
                          f"(only {', '.join(IMPORTED)})")
    return intrinsics(camera, where)


def intrinsics(camera: Camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    """K (3, 3) in the contract's pixels (= COLMAP's) and the distortion still in the image
    (None where there is none) of a camera of an imported model."""
    model = BY_NAME[camera.model]
    p = dict(zip(model.params, finite(camera.params, where, "params")))
    fx, fy = (p["f"], p["f"]) if "f" in p else (p["fx"], p["fy"])
    K = pinhole(fx, fy, p["cx"], p["cy"], where, (camera.width, camera.height))
    p.setdefault("k1", p.get("k", 0.0))  # one radial coefficient: k
    coeffs = np.array([number(p.get(name, 0.0), where, "a distortion parameter", -MAX_DISTORTION, MAX_DISTORTION)
                       for name in model.coeffs])
    return K, (Distortion(model.name, coeffs) if coeffs.any() else None)

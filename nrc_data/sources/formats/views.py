"""What every format's reader returns: per video a :class:`VideoListing` of :class:`CameraView`
s, one per frame, in the contract's convention, read from the source's camera files alone (no
image is decoded: ``pixels`` does that, one scene's job at a time).

The contract (the same for every format):

- camera frame OpenCV: +x right, +y down, +z forward; ``cam2world`` (4, 4) float64 maps camera
  points to world points, ``X_w = cam2world @ X_c``, its rotation orthonormal with det +1;
- ``K`` (3, 3) pinhole without skew, pixel (u, v) covering [u, u+1) x [v, v+1), so the centre of
  the top-left pixel is at (0.5, 0.5) and a centred principal point is (W/2, H/2);
- depth: z-depth in metres, 0 = invalid (``depth_scale`` converts a depth file's units).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nrc_data.sources.imports import IngestError


@dataclass(frozen=True)
class Distortion:
    """Lens distortion the image still holds, as OpenCV coefficients.

    ``coeffs`` (5,) or (8,) float64 is OpenCV's ``(k1, k2, p1, p2, k3[, k4, k5, k6])`` on
    normalised camera coordinates (``cv2.projectPoints`` / ``cv2.initUndistortRectifyMap`` take
    it as is, with K in OpenCV's pixel convention); with ``fisheye``, (4,) the ``(k1, k2, k3,
    k4)`` of OpenCV's equidistant fisheye model (``cv2.fisheye.projectPoints`` /
    ``initUndistortRectifyMap``). ``model`` is how the source named the model.
    """

    model: str
    coeffs: np.ndarray
    fisheye: bool = False


@dataclass
class CameraView:
    """One posed frame.

    ``K`` (3, 3) and ``width`` x ``height`` describe the pixel grid ``K`` refers to: the
    image's, or, where ``image_K`` is given, another camera's that the image (of
    ``image_size``, with its own ``image_K``) is resampled onto (ScanNet's depth grid).
    ``distortion`` is None for a pinhole image; ``depth`` (a file) times ``depth_scale`` gives
    metres; ``mask`` is a foreground mask (IDR's), ``labels`` a 16-bit instance map whose ids
    the video's ``classes`` name; ``near_far`` the source's (near, far) z range, or None.
    ``deviation`` is how far the source's rotation was off orthonormal (``cam2world``'s is
    repaired); ``name`` is the frame's file as its video names it, ``where`` how messages
    name the frame.
    """

    name: str
    where: str
    image: Path
    K: np.ndarray
    cam2world: np.ndarray
    width: int
    height: int
    deviation: float = 0.0
    distortion: Distortion | None = None
    depth: Path | None = None
    depth_scale: float | None = None
    mask: Path | None = None
    labels: Path | None = None
    near_far: tuple[float, float] | None = None
    image_K: np.ndarray | None = None
    image_size: tuple[int, int] | None = None

    def __post_init__(self):
        # Readers check their input; this only guards the contract against a reader's slip.
        K, pose = np.asarray(self.K, np.float64), np.asarray(self.cam2world, np.float64)
        problem = _contract_problem(K, pose, self.width, self.height)
        if problem:
            raise IngestError(f"{self.where}: {problem}")
        self.K, self.cam2world = K, pose
        self.width, self.height = int(self.width), int(self.height)

    def files(self) -> list[Path]:
        """Every file the frame needs."""
        return [p for p in (self.image, self.depth, self.mask, self.labels) if p is not None]


@dataclass
class VideoListing:
    """One video's frames as its camera files list them: the views (the plan puts them in
    natural order of their names: ``order``); the frames lacking a file (``missing``: one line
    each, naming it) or that the format itself skips (``lost``: ScanNet's lost poses), left out
    of ``views``; ``classes`` (instance id -> class name) where its frames have labels;
    ``to_source`` (4, 4), where the views' world is not the source's, maps the views' world
    points to the source's (IDR's normalisation); ``notes``: transforms applied, to say."""

    views: list[CameraView]
    missing: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    classes: dict[int, str] | None = None
    to_source: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)


def _contract_problem(K: np.ndarray, pose: np.ndarray, width, height) -> str | None:
    if K.shape != (3, 3) or not np.isfinite(K).all():
        return "K must be a finite 3x3 matrix"
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        return "K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return "focal lengths must be positive"
    if pose.shape != (4, 4) or not np.isfinite(pose).all() or not np.array_equal(pose[3], [0, 0, 0, 1]):
        return "cam2world must be a finite 4x4 rigid transform"
    R = pose[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-9 or np.linalg.det(R) < 0:
        return "cam2world's rotation must be orthonormal with det +1"
    for value in (width, height):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
            return f"image size must be positive integers, got {width!r} x {height!r}"
    return None

"""Camera conventions of the data contract, used by every stage.

- World: right-handed, metres, +y up.
- Camera: OpenCV, +x right, +y down, +z forward.
- ``cam2world`` (4, 4) maps camera points to the world: X_w = cam2world @ X_c.
- ``K`` (3, 3) pinhole intrinsics; pixel (u, v) covers [u, u+1) x [v, v+1), so its centre is
  (u + 0.5, v + 0.5) and a centred principal point is (W/2, H/2). Rays pass through centres.
- Depth is z-depth (along camera +z) in metres.

Headings: ``yaw`` turns about world +y; yaw 0 looks along world +z and a positive yaw turns
left (towards world +x). ``pitch`` positive looks down, as THOR's camera horizon does.
"""

from __future__ import annotations

import math

import numpy as np

# OpenGL / nerfstudio cameras look down -z with +y up: flip camera y and z to get OpenCV.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> np.ndarray:
    """(3, 3) K for square pixels with vertical field of view ``fov_deg`` (THOR's convention)."""
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"field of view must be in (0, 180) degrees, got {fov_deg}")
    f = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def check_pinhole(K, tol: float = 1e-6) -> np.ndarray:
    """``K`` as a (3, 3) float array; ValueError unless it is finite pinhole intrinsics with
    positive focal lengths, no skew and last row [0, 0, 1]: the only intrinsics the contract
    holds (the index stores fx fy cx cy, and every stage projects with them alone)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsics must be a finite 3x3 matrix with positive focal lengths, got {K.tolist()}")
    if abs(K[0, 1]) > tol * K[0, 0] or abs(K[1, 0]) > tol * K[1, 1]:
        raise ValueError(f"intrinsics have skew ({K[0, 1]:g}, {K[1, 0]:g} off the diagonal); only pinhole "
                         "intrinsics without skew are supported")
    if not np.allclose(K[2], [0, 0, 1], atol=tol):
        raise ValueError(f"intrinsics' last row must be [0, 0, 1], got {K[2].tolist()}")
    return K


def heading_vectors(yaw_deg: float, pitch_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame (right, down, forward) unit vectors of a camera with this heading."""
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    forward = np.array([math.sin(y) * math.cos(p), -math.sin(p), math.cos(y) * math.cos(p)])
    up = np.array([math.sin(y) * math.sin(p), math.cos(p), math.cos(y) * math.sin(p)])
    down = -up
    right = np.cross(down, forward)  # x = y cross z for a right-handed camera frame
    return right, down, forward


def pose_from_heading(position, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """(4, 4) cam2world of a camera at ``position`` (3,) with the given yaw and pitch."""
    right, down, forward = heading_vectors(yaw_deg, pitch_deg)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, down, forward
    pose[:3, 3] = np.asarray(position, dtype=np.float64)
    return pose


def invert_pose(cam2world: np.ndarray) -> np.ndarray:
    """(4, 4) world2cam of a rigid (4, 4) cam2world."""
    R, t = cam2world[:3, :3], cam2world[:3, 3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return inv


ORTHONORMAL = 1e-12  # max |R^T R - I| of a rotation as exact as float64 holds it (~1e-16) and then some


def orthonormalise_pose(cam2world, max_deviation: float = 1e-2) -> tuple[np.ndarray, float]:
    """(pose, deviation): ``cam2world`` (4, 4) with its rotation replaced by the nearest rotation
    (Frobenius norm: U V^T of its SVD, the polar decomposition's), and max |R^T R - I| of the
    rotation it had. Real trackers write poses rounded to 7-8 digits, whose R^T R is off
    identity by up to ~2e-4: those are kept, repaired. A pose already orthonormal to 1e-12 is
    returned unchanged, bit for bit. ValueError for a pose that is not 4x4, not finite, whose
    last row is not [0, 0, 0, 1], whose deviation exceeds ``max_deviation`` (a scale or shear:
    not a rotation), or whose rotation is a reflection."""
    m = _pose_matrix(cam2world)
    R = m[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # wild entries: inf or NaN, refused below
        deviation = float(np.abs(R.T @ R - np.eye(3)).max())
    if not deviation <= max_deviation:  # NaN included
        raise ValueError(f"pose's 3x3 part is not a rotation (R^T R differs from identity by {deviation:.2g}, "
                         f"more than {max_deviation:g})")
    if np.linalg.det(R) < 0:
        raise ValueError("pose's rotation is a reflection (determinant -1)")
    if deviation > ORTHONORMAL:
        U, _, Vt = np.linalg.svd(R)  # det(U V^T) = +1: R is near a rotation, not a reflection
        m = m.copy()
        m[:3, :3] = U @ Vt
    return m, deviation


def rigid_mask(cam2world: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """(N,) True where a (N, 4, 4) pose is a rigid transform: finite, last row [0, 0, 0, 1],
    rotation orthonormal to ``tol`` with determinant +1 (wild values give False, not numpy's
    warnings)."""
    m = np.asarray(cam2world, dtype=np.float64).reshape(-1, 4, 4)
    R = m[:, :3, :3]
    with np.errstate(all="ignore"):
        ok = np.isfinite(m).all(axis=(1, 2)) & (np.abs(m[:, 3] - [0, 0, 0, 1]).max(axis=1) <= tol)
        ok &= np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) <= tol
        ok[ok] &= np.linalg.det(R[ok]) > 0
    return ok


def _pose_matrix(cam2world, tol: float = 1e-4) -> np.ndarray:
    """``cam2world`` as a (4, 4) float array; ValueError unless finite with last row [0, 0, 0, 1]."""
    m = np.asarray(cam2world, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose must be 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("pose has non-finite entries")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=tol):
        raise ValueError(f"pose's last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    return m


def opengl_to_opencv(cam2world_gl) -> np.ndarray:
    """(4, 4) OpenCV cam2world from an OpenGL (x right, y up, z back) cam2world."""
    return np.asarray(cam2world_gl, dtype=np.float64) @ GL_TO_CV


def pixel_directions(K: np.ndarray, width: int, height: int, step: int = 1) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions through pixel centres, scaled so that z = 1.

    With z = 1, the ray parameter of a hit is its z-depth. With ``step`` > 1, only every
    step-th pixel of each row and column, from pixel step // 2 (the centres of step x step
    blocks): (ceil((H - step // 2) / step), ceil((W - step // 2) / step), 3).
    """
    u = np.arange(step // 2, width, step) + 0.5
    v = np.arange(step // 2, height, step) + 0.5
    uu, vv = np.meshgrid(u, v)
    x = (uu - K[0, 2]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def pixel_rays(K: np.ndarray, cam2world: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rays through the centres of pixels (u, v) (N,) (columns, rows): origins (N, 3)
    (the camera centre) and unit directions (N, 3)."""
    d = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones(len(u))], -1)
    d = d @ np.asarray(cam2world)[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(np.asarray(cam2world)[:3, 3], d.shape).copy(), d


def project_points(points_world: np.ndarray, K: np.ndarray, cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) world points: returns pixel coordinates (N, 2) (u, v) and z-depth (N,).

    A point at the centre of pixel (u, v) projects to (u + 0.5, v + 0.5); points with
    z <= 0 are behind the camera and their coordinates are meaningless.
    """
    world2cam = invert_pose(cam2world)
    pc = points_world @ world2cam[:3, :3].T + world2cam[:3, 3]
    z = pc[:, 2]
    safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
    u = K[0, 0] * pc[:, 0] / safe + K[0, 2]
    v = K[1, 1] * pc[:, 1] / safe + K[1, 2]
    return np.stack([u, v], axis=-1), z


def backproject_depth(depth: np.ndarray, K: np.ndarray, cam2world: np.ndarray, step: int = 1) -> np.ndarray:
    """(H, W, 3) world points of a (H, W) z-depth map (metres) through pixel centres; with
    ``step``, of the pixels ``pixel_directions`` takes (depth[step // 2::step, step // 2::step])."""
    h, w = depth.shape
    pc = pixel_directions(K, w, h, step) * depth[step // 2::step, step // 2::step, None]
    return pc @ cam2world[:3, :3].T + cam2world[:3, 3]

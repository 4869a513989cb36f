"""AI2-THOR / ProcTHOR metadata to the contract's pose and intrinsics.

THOR (Unity) is left-handed: x right, y up, z forward. With yaw theta = rotation.y and pitch
phi = cameraHorizon (positive looks down): forward f = (sin t cos p, -sin p, cos t cos p),
right r = (cos t, 0, -sin t), up u = (sin t sin p, cos p, cos t sin p). Flipping world z
(M = diag(1, 1, -1)) gives a right-handed world with y up, in which the OpenCV camera's
rotation is [M r, -M u, M f] (determinant +1). ``fieldOfView`` is vertical.
"""

from __future__ import annotations

import math

import numpy as np

FLIP_Z = np.diag([1.0, 1.0, -1.0])


def thor_intrinsics(fov_deg: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K from THOR's vertical field of view: fx = fy = (H/2) / tan(fov/2)."""
    f = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def thor_cam2world(camera_position: dict, rotation_y_deg: float, horizon_deg: float) -> np.ndarray:
    """(4, 4) OpenCV cam2world in the z-flipped THOR world, from metadata["cameraPosition"],
    agent rotation y and cameraHorizon (degrees)."""
    t, p = math.radians(rotation_y_deg), math.radians(horizon_deg)
    f = np.array([math.sin(t) * math.cos(p), -math.sin(p), math.cos(t) * math.cos(p)])
    r = np.array([math.cos(t), 0.0, -math.sin(t)])
    u = np.array([math.sin(t) * math.sin(p), math.cos(p), math.cos(t) * math.sin(p)])
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = FLIP_Z @ r, -(FLIP_Z @ u), FLIP_Z @ f
    pose[:3, 3] = FLIP_Z @ np.array([camera_position["x"], camera_position["y"], camera_position["z"]], float)
    return pose


def from_event_metadata(metadata: dict, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, cam2world) of a THOR event's metadata."""
    agent = metadata["agent"]
    pose = thor_cam2world(metadata["cameraPosition"], agent["rotation"]["y"], agent["cameraHorizon"])
    return thor_intrinsics(metadata["fov"], width, height), pose

"""Each image's pose as COLMAP poses it (src/colmap/scene/image.h, frame.h, rig.h).

Before COLMAP 3.12 an image entry holds its world-to-camera pose. From 3.12 on a model also
has rigs (sensors with fixed poses relative to a reference sensor: ``sensor_from_rig``) and
frames (a rig at one instant: ``rig_from_world``, and the images its cameras took then): an
image's pose is ``cam_from_world = sensor_from_rig(its camera) * rig_from_world(its frame)``,
which COLMAP reads, ignoring the image entry's (which it writes as that product). The frames'
are read here too; an image entry that disagrees is said. A model of one-camera rigs (what
COLMAP makes of an ordinary capture) is the same as one without rigs.
"""

from __future__ import annotations

import numpy as np

from nrc_data.sources.imports import IngestError

from .checks import finite
from .colmap_model import Image, Model, Rig

# An image entry this far from its frame's pose (radians; its centre's distance over max(1, |c|))
# differs from it: COLMAP writes both in 17 digits, a hand-written 7 digits are off by 1e-7.
DISAGREE = 1e-6

WorldToCamera = tuple[np.ndarray, np.ndarray]  # R (3, 3), t (3,): X_c = R X_w + t


def image_where(model: Model, image: Image) -> str:
    """How messages name an image entry."""
    return f"{model.path('images')} image {image.image_id} ({image.name})"


def world_to_camera(model: Model) -> tuple[dict[int, WorldToCamera], list[str]]:
    """Each image's world-to-camera (R, t) by its id, and what to say of them: where the model
    has rigs of several cameras (their images are posed by their frames) and where image
    entries disagree with their frames."""
    own = {im.image_id: rigid(im.qvec, im.tvec, image_where(model, im)) for im in model.images}
    if model.frames is None:
        return own, []
    from_frames = _frame_poses(model)
    poses = {}
    for im in model.images:
        where = image_where(model, im)
        if im.image_id not in from_frames:
            raise IngestError(f"{where}: in no frame of {model.path('frames').name} (COLMAP poses an image by its frame)")
        frame_id, sensor, R, t = from_frames[im.image_id]
        if sensor != ("CAMERA", im.camera_id):
            raise IngestError(f"{where}: of camera {im.camera_id}, but {model.path('frames').name} frame {frame_id} "
                              f"lists it as {sensor[0].lower()} {sensor[1]}'s")
        poses[im.image_id] = (R, t)
    return poses, _rig_notes(model, from_frames) + _disagreement_notes(model, own, poses)


def _frame_poses(model: Model) -> dict[int, tuple[int, tuple[str, int], np.ndarray, np.ndarray]]:
    """{image id: (frame id, sensor, R, t)} for every camera image the frames list."""
    out = {}
    for frame in model.frames.values():
        where = f"{model.path('frames')} frame {frame.frame_id}"
        rig = model.rigs.get(frame.rig_id)
        if rig is None:
            raise IngestError(f"{where}: refers to rig {frame.rig_id}, which {model.path('rigs').name} does not hold")
        R_rig, t_rig = rigid(*frame.rig_from_world, f"{where}'s rig_from_world")
        for sensor, data_id in frame.data:
            if sensor[0] != "CAMERA":
                continue  # an IMU's measurement
            R_s, t_s = _sensor_from_rig(model, rig, sensor, frame.frame_id)
            if data_id in out:
                raise IngestError(f"{where}: lists image {data_id}, which frame {out[data_id][0]} lists too")
            out[data_id] = (frame.frame_id, sensor, R_s @ R_rig, R_s @ t_rig + t_s)
    return out


def _sensor_from_rig(model: Model, rig: Rig, sensor: tuple[str, int], frame_id: int) -> WorldToCamera:
    if sensor not in rig.sensors:
        raise IngestError(f"{model.path('frames')} frame {frame_id}: lists an image of camera {sensor[1]}, which is no "
                          f"sensor of rig {rig.rig_id}")
    pose = rig.sensors[sensor]
    if pose is not None:
        return rigid(*pose, f"{model.path('rigs')} rig {rig.rig_id}'s camera {sensor[1]}")
    if sensor == next(iter(rig.sensors)):
        return np.eye(3), np.zeros(3)  # the reference sensor: the rig's frame
    raise IngestError(f"{model.path('rigs')} rig {rig.rig_id}: camera {sensor[1]} has no pose in the rig (HAS_POSE 0), "
                      f"so frame {frame_id}'s image of it cannot be posed")


def _rig_notes(model: Model, from_frames: dict) -> list[str]:
    """One line where rigs of several cameras hold the images: which, and how many frames."""
    rigs = []
    for rig in model.rigs.values():
        cameras = [sensor_id for kind, sensor_id in rig.sensors if kind == "CAMERA"]
        frames = {frame_id for frame_id, sensor, _, _ in from_frames.values() if sensor[1] in cameras
                  and model.frames[frame_id].rig_id == rig.rig_id}
        if len(cameras) > 1 and frames:
            rigs.append(f"rig {rig.rig_id} of cameras {', '.join(map(str, cameras))} ({len(frames)} frames)")
    if not rigs:
        return []
    return [f"posed by their frames' rig poses and their cameras' in the rig: {'; '.join(rigs)}; one video, its "
            "images in name order"]


def _disagreement_notes(model: Model, own: dict[int, WorldToCamera], poses: dict[int, WorldToCamera]) -> list[str]:
    """One line where image entries hold other poses than their frames give (an images file
    edited by a tool that left the frames as they were): how many, by how much."""
    angles, shifts = [], []
    for image_id, (R, t) in poses.items():
        R_own, t_own = own[image_id]
        cos = np.clip((np.trace(R_own.T @ R) - 1.0) / 2.0, -1.0, 1.0)
        centre, centre_own = -R.T @ t, -R_own.T @ t_own
        angles.append(float(np.arccos(cos)))
        shifts.append(float(np.linalg.norm(centre - centre_own) / max(1.0, np.linalg.norm(centre))))
    off = sum(a > DISAGREE or s > DISAGREE for a, s in zip(angles, shifts))
    if not off:
        return []
    return [f"{off} image(s) of {model.path('images').name} hold other poses than their frames of "
            f"{model.path('frames').name} (up to {np.degrees(max(angles)):.3g} deg, {max(shifts):.3g} of the camera "
            "centre's distance): the frames' are read, as COLMAP reads them"]


def rigid(qvec, tvec, where: str) -> WorldToCamera:
    """(R, t) of a COLMAP pose: a Hamilton quaternion (qw, qx, qy, qz), normalised (IngestError
    where |q| is off 1 by more than 1e-3), and a translation."""
    q = finite(qvec, where, "the quaternion")
    t = finite(tvec, where, "the translation")
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:
        raise IngestError(f"{where}: the quaternion must have unit length, got |q| = {norm:g}")
    w, x, y, z = q / norm
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return R, t


def quaternion(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (qw, qx, qy, qz), qw >= 0, of a rotation R (3, 3): what ``rigid``
    turns back into R (Shepperd's method, from the largest of the trace and the diagonal)."""
    trace = np.trace(R)
    i = int(np.argmax([trace, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4]
    q = np.array(q) / np.linalg.norm(q)
    return -q if q[0] < 0 else q

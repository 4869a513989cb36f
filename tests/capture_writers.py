"""Writers of small captures in each format, from known cameras, for the importers' tests; and
the projections those tests check the imported cameras with.

Each writer follows the format's published layout and uses none of the readers' code: its
own quaternion conversion, model table, axis conversions. Poses given to the writers are
OpenCV world-to-camera (R, t) or cam2world matrices; intrinsics in the format's own
convention (said per writer). Images are small synthetic pictures written with cv2.imwrite.
The projections are written here too, independently of the readers: the contract's pinhole
by hand, OpenCV's ``projectPoints`` for distortion.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from nrc_data.sources.imports import IngestError

# COLMAP model ids and parameter counts (src/colmap/sensor/models.h).
COLMAP_MODEL_IDS = {"SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4), "RADIAL": (3, 5),
                    "OPENCV": (4, 8), "OPENCV_FISHEYE": (5, 8), "FULL_OPENCV": (6, 12), "FOV": (7, 5),
                    "SIMPLE_RADIAL_FISHEYE": (8, 4), "RADIAL_FISHEYE": (9, 5), "THIN_PRISM_FISHEYE": (10, 12),
                    "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16), "SIMPLE_DIVISION": (12, 4), "DIVISION": (13, 5),
                    "SIMPLE_FISHEYE": (14, 3), "FISHEYE": (15, 4), "EUCM": (16, 6), "EQUIRECTANGULAR": (17, 2)}


# --- geometry helpers -----------------------------------------------------------------------

def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) OpenCV cam2world of a camera at ``eye`` looking at ``target``, image up ~ ``up``."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def world_to_camera(cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X_c = R X_w + t."""
    R = cam2world[:3, :3].T
    return R, -R @ cam2world[:3, 3]


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Hamilton (qw, qx, qy, qz) of a rotation matrix (Shepperd's method), qw >= 0."""
    m = np.asarray(R, np.float64)
    trace = np.trace(m)
    candidates = [trace, m[0, 0], m[1, 1], m[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def orbit_poses(n: int, centre=(0.0, 0.0, 0.0), radius: float = 4.0, height: float = 1.0,
                seed: int = 0) -> list[np.ndarray]:
    """``n`` OpenCV cam2world matrices on a jittered ring, all looking at ``centre``."""
    rng = np.random.default_rng(seed)
    centre = np.asarray(centre, np.float64)
    poses = []
    for i in range(n):
        angle = 2 * np.pi * i / n + rng.uniform(-0.2, 0.2)
        eye = centre + [radius * np.cos(angle), radius * np.sin(angle), height + rng.uniform(-0.3, 0.3)]
        poses.append(look_at(eye, centre + rng.uniform(-0.2, 0.2, 3)))
    return poses


def write_image(path: Path, width: int, height: int, seed: int = 0, channels: int = 3) -> Path:
    """A small synthetic picture (gradient plus noise) of ``width`` x ``height``."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    base = (255 * (u / max(width - 1, 1) + v / max(height - 1, 1)) / 2).astype(np.float64)
    layers = [base, base[::-1], np.full_like(base, 40.0 * (seed % 6))][:channels]
    picture = np.clip(np.stack(layers, axis=-1) + rng.normal(0, 8, (height, width, channels)), 0, 255)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), picture.astype(np.uint8).squeeze()):
        raise OSError(f"cv2.imwrite failed for {path}")
    return path


def with_exif_orientation(data: bytes, orientation: int, order: str = "MM") -> bytes:
    """JPEG or PNG bytes with an EXIF orientation tag (TIFF 6.0: IFD0 entry 0x0112, one SHORT)
    in a JPEG APP1 "Exif" segment after SOI, or a PNG eXIf chunk before the first IDAT."""
    import zlib

    e = ">" if order == "MM" else "<"
    tiff = (order.encode() + struct.pack(e + "HI", 42, 8) + struct.pack(e + "H", 1)
            + struct.pack(e + "HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(e + "I", 0))
    if data[:2] == b"\xff\xd8":
        body = b"Exif\0\0" + tiff
        return data[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + data[2:]
    at = data.index(b"IDAT") - 4
    chunk = struct.pack(">I", len(tiff)) + b"eXIf" + tiff + struct.pack(">I", zlib.crc32(b"eXIf" + tiff))
    return data[:at] + chunk + data[at:]


def truncated(path: Path, keep: float = 0.6) -> Path:
    """Cut the file at ``path`` to ``keep`` of its bytes, as an interrupted copy leaves it."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


# --- COLMAP ---------------------------------------------------------------------------------

@dataclass
class ColmapCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: list[float]


@dataclass
class ColmapImage:
    """An image with its OpenCV world-to-camera (R, t)."""

    image_id: int
    R: np.ndarray
    t: np.ndarray
    camera_id: int
    name: str
    points2d: list[tuple[float, float, int]] = field(default_factory=list)


def write_colmap_text(model_dir: Path, cameras: list[ColmapCamera], images: list[ColmapImage]) -> None:
    """cameras.txt, images.txt (two lines per image) and an empty points3D.txt."""
    model_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(cameras)}"]
    lines += [" ".join([str(c.camera_id), c.model, str(c.width), str(c.height)] + [repr(float(p)) for p in c.params])
              for c in cameras]
    (model_dir / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(images)}"]
    for im in images:
        q = quaternion_from_rotation(im.R)
        lines.append(" ".join([str(im.image_id)] + [repr(float(v)) for v in (*q, *im.t)]
                              + [str(im.camera_id), im.name]))
        lines.append(" ".join(f"{x!r} {y!r} {pid}" for x, y, pid in im.points2d))
    (model_dir / "images.txt").write_text("\n".join(lines) + "\n")
    (model_dir / "points3D.txt").write_text("# 3D point list\n")


def write_colmap_binary(model_dir: Path, cameras: list[ColmapCamera], images: list[ColmapImage]) -> None:
    """cameras.bin, images.bin and an empty points3D.bin, little endian per COLMAP's format."""
    model_dir.mkdir(parents=True, exist_ok=True)
    out = [struct.pack("<Q", len(cameras))]
    for c in cameras:
        model_id, n = COLMAP_MODEL_IDS[c.model]
        assert len(c.params) == n, (c.model, c.params)
        out.append(struct.pack("<iiQQ", c.camera_id, model_id, c.width, c.height))
        out.append(struct.pack(f"<{n}d", *c.params))
    (model_dir / "cameras.bin").write_bytes(b"".join(out))
    out = [struct.pack("<Q", len(images))]
    for im in images:
        q = quaternion_from_rotation(im.R)
        out.append(struct.pack("<i4d3di", im.image_id, *q, *im.t, im.camera_id))
        out.append(im.name.encode("utf-8") + b"\0")
        out.append(struct.pack("<Q", len(im.points2d)))
        out += [struct.pack("<ddq", x, y, pid) for x, y, pid in im.points2d]
    (model_dir / "images.bin").write_bytes(b"".join(out))
    (model_dir / "points3D.bin").write_bytes(struct.pack("<Q", 0))


def colmap_scene(seed: int = 0) -> tuple[list[ColmapCamera], list[ColmapImage], list[np.ndarray]]:
    """Five cameras (one per supported model, sizes differing) and six images whose ids are
    not in name order; also the images' OpenCV cam2world, in the list's order."""
    cameras = [ColmapCamera(3, "SIMPLE_PINHOLE", 64, 48, [55.0, 32.0, 24.0]),
               ColmapCamera(1, "PINHOLE", 80, 60, [70.0, 72.5, 41.3, 29.1]),
               ColmapCamera(7, "SIMPLE_RADIAL", 64, 48, [52.0, 31.2, 24.7, -0.08]),
               ColmapCamera(2, "RADIAL", 72, 54, [60.0, 36.5, 26.5, -0.1, 0.02]),
               ColmapCamera(5, "OPENCV", 64, 48, [58.0, 57.0, 32.4, 23.6, -0.12, 0.03, 0.001, -0.002])]
    poses = orbit_poses(6, seed=seed)
    specs = [(17, 3, "frame_05.png"), (2, 1, "frame_01.png"), (9, 7, "frame_03.png"),
             (4, 2, "frame_00.png"), (30, 5, "frame_04.png"), (11, 1, "sub/frame_02.png")]
    images = []
    for (image_id, camera_id, name), pose in zip(specs, poses):
        R, t = world_to_camera(pose)
        images.append(ColmapImage(image_id, R, t, camera_id, name, [(10.5, 20.25, 7), (3.0, 4.0, -1)]))
    return cameras, images, poses


def write_colmap_capture(root: Path, cameras: list[ColmapCamera], images: list[ColmapImage],
                         model_dir: str = "sparse/0", binary: bool = True, text: bool = True) -> None:
    """``root/images/<name>`` at each camera's size plus the model(s) in ``root/model_dir``."""
    sizes = {c.camera_id: (c.width, c.height) for c in cameras
             if all(isinstance(v, int) and v > 0 for v in (c.width, c.height))}  # bad sizes: tests
    for i, im in enumerate(images):
        w, h = sizes.get(im.camera_id, (64, 48))
        write_image(root / "images" / im.name, w, h, seed=i)
    if binary:
        write_colmap_binary(root / model_dir, cameras, images)
    if text:
        write_colmap_text(root / model_dir, cameras, images)


def colmap_rig_capture(root: Path, binary: bool, cameras_per_rig: int = 2, seed: int = 1):
    """A COLMAP model synthesised and written by COLMAP itself (pycolmap): two rigs of
    ``cameras_per_rig`` cameras, three frames each; its images written at the cameras' size.
    Returns the reconstruction."""
    import pycolmap

    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 2, cameras_per_rig, 3
    options.num_points3D, options.camera_width, options.camera_height = 20, 64, 48
    options.camera_params = [60.0, 32.0, 24.0, 0.01]  # SIMPLE_RADIAL
    pycolmap.set_random_seed(seed)
    reconstruction = pycolmap.synthesize_dataset(options)
    (root / "sparse" / "0").mkdir(parents=True)
    (reconstruction.write_binary if binary else reconstruction.write_text)(str(root / "sparse" / "0"))
    for image in reconstruction.images.values():
        write_image(root / "images" / image.name, 64, 48, seed=image.image_id)
    return reconstruction


# --- LLFF -----------------------------------------------------------------------------------

def llff_matrix(cam2world: np.ndarray, hwf) -> np.ndarray:
    """LLFF's 3x5 [R | t | hwf] of an OpenCV cam2world: LLFF's rotation columns are (down,
    right, backwards) = (OpenCV y, OpenCV x, -OpenCV z)."""
    R = cam2world[:3, :3]
    llff_R = np.stack([R[:, 1], R[:, 0], -R[:, 2]], axis=1)
    return np.concatenate([llff_R, cam2world[:3, 3:4], np.asarray(hwf, np.float64).reshape(3, 1)], axis=1)


def write_llff(root: Path, cam2worlds: list[np.ndarray], hwf, bounds, names: list[str],
               folders: dict[str, tuple[int, int]]) -> None:
    """poses_bounds.npy (N x 17: 3x5 row-major then near, far) and, per folder name, the
    images ``names`` (row i's image is names[i]) at that (width, height)."""
    rows = [np.concatenate([llff_matrix(p, hwf).ravel(), b]) for p, b in zip(cam2worlds, bounds)]
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "poses_bounds.npy", np.stack(rows))
    for folder, (w, h) in folders.items():
        for i, name in enumerate(names):
            write_image(root / folder / name, w, h, seed=i)


# --- IDR / NeuS -----------------------------------------------------------------------------

def scale_matrix(centre, radius: float) -> np.ndarray:
    """IDR's scale_mat: maps the unit sphere onto the sphere (centre, radius) of the world."""
    S = np.eye(4)
    S[:3, :3] *= radius
    S[:3, 3] = centre
    return S


def write_idr(root: Path, K_idr: list[np.ndarray], cam2worlds: list[np.ndarray], scale_mat: np.ndarray,
              size: tuple[int, int], image_dir: str = "image", masks: bool = True,
              projective_scale: float = 1.0, name: str = "cameras_sphere.npz",
              names: list[str] | None = None) -> dict[str, np.ndarray]:
    """cameras_sphere.npz with world_mat_i = s * K_idr @ [R | t] padded to 4x4 (world-to-
    image of the source world, IDR's pixel centres at integers) and scale_mat_i; camera i's
    image ``names[i]`` (default DTU's ``000000.png``..) and, if asked, its mask (the same name,
    default ``000.png``..). Returns the arrays written."""
    arrays = {}
    for i, (K, pose) in enumerate(zip(K_idr, cam2worlds)):
        R, t = world_to_camera(pose)
        P = np.eye(4)
        P[:3, :4] = projective_scale * np.asarray(K) @ np.hstack([R, t[:, None]])
        arrays[f"world_mat_{i}"] = P
        arrays[f"scale_mat_{i}"] = scale_mat
        write_image(root / image_dir / (names[i] if names else f"{i:06d}.png"), *size, seed=i)
        if masks:
            write_image(root / "mask" / (names[i] if names else f"{i:03d}.png"), *size, seed=i, channels=1)
    root.mkdir(parents=True, exist_ok=True)
    np.savez(root / name, **arrays)
    return arrays


# --- transforms.json and RGB-D folders -------------------------------------------------------

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera axes (x right, y up, z back) from OpenCV's


def write_transforms_json(root: Path, cam2worlds: list[np.ndarray], K: np.ndarray, size: tuple[int, int],
                          names: list[str]) -> Path:
    """transforms.json listing frame i as ``images/<names[i]>`` with OpenGL camera-to-world
    ``cam2worlds[i] @ diag(1, -1, -1, 1)`` and the global pinhole ``K`` (contract pixels)."""
    frames = []
    for i, (name, pose) in enumerate(zip(names, cam2worlds)):
        write_image(root / "images" / name, *size, seed=i)
        frames.append({"file_path": f"images/{name}", "transform_matrix": (pose @ GL_FROM_CV).tolist()})
    doc = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": size[0], "h": size[1],
           "frames": frames}
    (root / "transforms.json").write_text(json.dumps(doc))
    return root / "transforms.json"


def write_rgbd_folder(root: Path, cam2worlds: list[np.ndarray], size: tuple[int, int], stems: list[str]) -> None:
    """A 7-Scenes style folder: frame i as ``<stems[i]>.color.png`` and ``<stems[i]>.pose.txt``
    (4x4 OpenCV camera-to-world, full precision); no depth."""
    for i, (stem, pose) in enumerate(zip(stems, cam2worlds)):
        write_image(root / f"{stem}.color.png", *size, seed=i)
        np.savetxt(root / f"{stem}.pose.txt", pose, fmt="%.17g")


# --- ScanNet --------------------------------------------------------------------------------

def write_scannet(root: Path, cam2worlds: list[np.ndarray], K_colour: np.ndarray, K_depth: np.ndarray,
                  colour_size: tuple[int, int], depth_size: tuple[int, int], lost: tuple[int, ...] = (),
                  depth_mm: float = 1500.0) -> None:
    """A SensReader export: color/i.jpg, depth/i.png (uint16 mm), pose/i.txt (4x4 cam2world,
    -inf for frames in ``lost``), intrinsic/{intrinsic,extrinsic}_{color,depth}.txt, the
    intrinsics 4x4 with ScanNet's pixel centres at integers; written like SensorData.py
    (np.savetxt '%f' per row)."""
    for folder in ("color", "depth", "pose", "intrinsic"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for name, matrix in (("intrinsic_color", _pad(K_colour)), ("intrinsic_depth", _pad(K_depth)),
                         ("extrinsic_color", np.eye(4)), ("extrinsic_depth", np.eye(4))):
        _savetxt(root / "intrinsic" / f"{name}.txt", matrix)
    for i, pose in enumerate(cam2worlds):
        write_image(root / "color" / f"{i}.jpg", *colour_size, seed=i)
        depth = np.full(depth_size[::-1], depth_mm + 10 * i, np.uint16)
        depth[: depth_size[1] // 4] = 0  # a band without depth
        cv2.imwrite(str(root / "depth" / f"{i}.png"), depth)
        _savetxt(root / "pose" / f"{i}.txt", np.full((4, 4), -np.inf) if i in lost else pose)


def _pad(K: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = K
    return out


def _savetxt(path: Path, matrix: np.ndarray) -> None:
    with open(path, "w") as f:
        for row in np.asarray(matrix, np.float32):
            np.savetxt(f, row[np.newaxis], fmt="%f")


# --- projections and checks ------------------------------------------------------------------

def project_contract(K: np.ndarray, cam2world: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 2) continuous contract pixel coordinates of world points X (N, 3): u = fx x/z + cx
    (pixel floor(u) holds it)."""
    world2cam = np.linalg.inv(cam2world)
    Xc = X @ world2cam[:3, :3].T + world2cam[:3, 3]
    assert (Xc[:, 2] > 0).all()
    return np.stack([K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2], K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]], axis=1)


def project_opencv(K_cv: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray, dist=None) -> np.ndarray:
    """cv2.projectPoints of world points with world-to-camera (R, t): OpenCV pixels, centres
    at integers (add 0.5 for the contract's)."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    uv, _ = cv2.projectPoints(np.asarray(X, np.float64).reshape(-1, 1, 3), rvec, np.asarray(t, np.float64),
                              np.asarray(K_cv, np.float64), None if dist is None else np.asarray(dist, np.float64))
    return uv.reshape(-1, 2)


def points_in_front(cam2world: np.ndarray, n: int = 12, seed: int = 0, spread: float = 0.3) -> np.ndarray:
    """(n, 3) world points 2-5 units in front of the camera, within ``spread`` * depth sideways."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(2.0, 5.0, n)
    xy = rng.uniform(-spread, spread, (n, 2)) * z[:, None]
    Xc = np.column_stack([xy, z])
    return Xc @ cam2world[:3, :3].T + cam2world[:3, 3]


def shifted(K: np.ndarray, delta: float) -> np.ndarray:
    out = np.array(K, np.float64)
    out[0, 2] += delta
    out[1, 2] += delta
    return out


def expect_error(call, *fragments: str) -> str:
    """Run ``call``; it must raise a one-line IngestError containing every fragment."""
    with pytest.raises(IngestError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    if os.environ.get("SHOW_ERRORS"):  # SHOW_ERRORS=1 pytest -s: read the messages
        print("\n   ", message)
    return message


def blob_image(shape: tuple[int, int], centres: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """float32 (H, W) image of Gaussian dots at OpenCV-pixel ``centres`` (N, 2)."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    image = np.zeros((h, w))
    for cu, cv in centres:
        image += np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma**2))
    return image.astype(np.float32)


def blob_centroid(image: np.ndarray, near: np.ndarray, radius: int = 6) -> np.ndarray:
    """Intensity centroid (OpenCV pixels) of the window of ``radius`` around ``near``."""
    u0, v0 = int(round(near[0])), int(round(near[1]))
    window = image[v0 - radius:v0 + radius + 1, u0 - radius:u0 + radius + 1].astype(np.float64)
    v, u = np.mgrid[v0 - radius:v0 + radius + 1, u0 - radius:u0 + radius + 1]
    return np.array([(window * u).sum(), (window * v).sum()]) / window.sum()


# --- imports end to end ---------------------------------------------------------------------

def import_shard_verify(fmt: str, src: Path, tmp: Path, **options) -> tuple[dict, list]:
    """Import ``src`` with the library, shard it (every scene to train), verify both; return the
    frame manifest and every imported frame read back through FrameReader, in index order."""
    from nrc_data.contract.manifest import load_index
    from nrc_data.contract.reader import FrameReader
    from nrc_data.datasets.shard import ShardConfig, shard
    from nrc_data.datasets.verify import verify
    from nrc_data.sources.formats import ingest
    from nrc_data.sources.imports import IngestOptions

    manifest, _ = ingest(fmt, src, tmp / "frames", IngestOptions(**options))
    shard(tmp / "frames", tmp / "pairs", ShardConfig(window=2, split=(("train", 1.0),)))
    for root in (tmp / "frames", tmp / "pairs"):
        report = verify(root, decode=True)
        assert report.ok, report.problems
    with FrameReader(tmp / "frames") as reader:
        frames = [reader.frame(row) for row in load_index(tmp / "frames", manifest).to_pylist()]
    return manifest, frames


def assert_projects_like(frame, K_true: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                         dist=None, atol: float = 1e-6) -> None:
    """World points X (N, 3) land where OpenCV's projectPoints puts them with the true camera
    (K_true in OpenCV's pixels, world-to-camera R, t), +0.5 for the contract's pixel centres,
    projected with the imported record's K and cam2world."""
    got = project_contract(np.array(frame.record["K"]), np.array(frame.record["cam2world"]), X)
    np.testing.assert_allclose(got, project_opencv(K_true, R, t, X, dist) + 0.5, atol=atol)

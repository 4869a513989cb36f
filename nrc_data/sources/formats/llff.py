"""LLFF captures: ``poses_bounds.npy`` with ``images/`` (or a downscaled ``images_N/``, named by
``image_dir``); the capture is one video.

``poses_bounds.npy`` is an N x 17 float array: per image a 3x5 matrix, row-major,
``[R | t | hwf]`` (R's columns are the camera's down, right and backwards axes in the world,
t the camera centre, hwf = (height, width, focal) in pixels of the images the poses were
computed for), then the view's near and far depth bounds.

Transforms applied, and none other (no recentering, no ``bd_factor`` rescaling, no
spherify: the world stays LLFF's, i.e. COLMAP's):

- axes: OpenCV (right, down, forward) = LLFF columns (1, 0, -2). Check against NeRF's
  ``load_llff.py``: it builds OpenGL (right, up, backwards) as ``[col 1, -col 0, col 2]``;
  OpenCV is OpenGL with y and z negated: ``[col 1, col 0, -col 2]``.
- intrinsics: fx = focal * W / w, fy = focal * H / h for images of W x H (LLFF divides focal
  by the nominal factor; the ratio of real sizes is exact for a pixel-area resize in the
  contract's convention, where a resize maps u to u * W / w), principal point at (W/2, H/2).
  LLFF takes the principal point as the image centre; its poses come from COLMAP, whose
  (unrefined) principal point is the centre in COLMAP's = the contract's pixel convention.
  (NeRF's ray code casts rays through integer pixel coordinates with that centre, half a
  pixel off this convention; we follow COLMAP's geometry, not that.)
- distortion: LLFF itself ignores it, but its captures carry the COLMAP model its poses came
  from: where ``sparse/0/cameras.bin`` (or ``cameras.txt``) is there (read by the COLMAP
  importer's readers), its camera replaces hwf's (the same focal length, refused if not, and
  the same size; COLMAP's principal point rather than the centre LLFF assumes), scaled to the
  images, and its distortion is undone as the COLMAP importer undoes it (``pixels``), said in
  the report; ``undistort`` False keeps the images as they are, with LLFF's camera. LLFF's
  ``imgs2poses.py`` takes one camera for every image: a model of several is refused.
- near/far: kept per view as ``near_far`` (z-depths, as LLFF computes them), in each frame's
  record.
- a rotation off orthonormal by at most 1e-2 is repaired to the nearest rotation (SVD, and
  counted); beyond that the row is refused.

Images are matched to rows by position among the files LLFF itself takes (names ending in
``JPG``, ``jpg`` or ``png``), in the order ``frame_order`` names: natural (row i for the i-th
image by the number in its name) or sorted (as LLFF's ``imgs2poses.py``, which sorts COLMAP's
image names, and NeRF's ``load_llff.py`` list them); without it, refused where the two orders
differ (names not zero-padded; see ``order``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nrc_data.sources.imports import IngestError, IngestOptions

from .checks import MAX_COORDINATE, finite, image_size, number, pinhole, pose_from_rt, positive_int
from .colmap_cameras import Camera, camera_intrinsics
from .colmap_model import read_cameras_binary, read_cameras_text
from .order import in_camera_order
from .views import CameraView, VideoListing

CAPTURE = "an LLFF capture (poses_bounds.npy and images/)"
OPTIONS = ("image_dir", "frame_order", "undistort")
SPARSE = Path("sparse") / "0"  # where LLFF's imgs2poses.py leaves COLMAP's model
TOOLS = "LLFF's imgs2poses.py and NeRF's load_llff.py"  # that list the images in sorted order

# LLFF's own filter (load_llff.py: f.endswith('JPG') or f.endswith('jpg') or f.endswith('png')).
IMAGE_SUFFIXES = ("JPG", "jpg", "png")


@dataclass
class LLFFCapture:
    """The views, and per row the bounds (N, 2) = (near, far) and hwf (N, 3) as stored; the
    COLMAP camera that replaced hwf's, and its file, where one did."""

    views: list[CameraView]
    bounds: np.ndarray
    hwf: np.ndarray
    camera: Camera | None = None
    camera_file: Path | None = None


def videos_of(path: Path) -> list[Path] | None:
    return [path] if (path / "poses_bounds.npy").is_file() else None


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    capture = read_llff(path, options.image_dir or "images", options.frame_order, options.undistort)
    notes = []
    if capture.camera is not None:
        c, K = capture.camera, capture.views[0].K
        undone = "its distortion undone" if capture.views[0].distortion is not None else "no distortion"
        notes.append(f"the camera of {capture.camera_file.relative_to(path).as_posix()} ({c.model}, params "
                     f"{' '.join(f'{v:g}' for v in c.params)}) replaces poses_bounds.npy's: {undone}, its principal "
                     f"point for the image centre (cx {K[0, 2]:g}, cy {K[1, 2]:g} at the images' size); pass "
                     "`undistort` to keep the images as they are")
    return VideoListing(capture.views, notes=notes)


def read_llff(root: Path, images: str = "images", order: str | None = None, undistort: bool = True) -> LLFFCapture:
    """Read ``root/poses_bounds.npy`` with the images in ``root/<images>`` (e.g. "images_4"),
    ``order`` the order its rows follow ("natural", "sorted"; None: the two must be the same);
    with ``undistort``, the camera of ``root/sparse/0/cameras.*`` where there is one."""
    root = Path(root)
    path = root / "poses_bounds.npy"
    table = load_poses_bounds(path)
    files = list_images(root / images)
    if len(files) != len(table):
        raise IngestError(f"{path}: {len(table)} poses but {len(files)} images in {root / images}")
    files = in_camera_order(files, root, order, f"{path.name}'s rows are matched to the images", TOOLS)
    views = [_view(row, file, f"{path} row {i} ({file.name})") for i, (row, file) in enumerate(zip(table, files))]
    capture = LLFFCapture(views, table[:, 15:17].copy(), table[:, [4, 9, 14]].copy())
    found = sparse_camera(root) if undistort else None
    if found is not None:
        capture.camera_file, capture.camera = found
        capture.views = [_with_camera(view, hwf, *found) for view, hwf in zip(views, capture.hwf)]
    return capture


def sparse_camera(root: Path) -> tuple[Path, Camera] | None:
    """(its file, the camera) of ``root/sparse/0/cameras.bin`` (else ``cameras.txt``, as COLMAP
    prefers the binary model), read by the COLMAP importer's readers; None where neither is
    there; IngestError for a model of more or fewer than one camera."""
    for name, read in (("cameras.bin", read_cameras_binary), ("cameras.txt", read_cameras_text)):
        path = root / SPARSE / name
        if path.is_file():
            cameras = read(path)
            if len(cameras) != 1:
                raise IngestError(f"{path}: holds {len(cameras)} cameras, but poses_bounds.npy has one (LLFF's "
                                  "imgs2poses.py takes the first for every image); pass `undistort` to import the "
                                  "images as they are, with poses_bounds.npy's camera")
            return path, next(iter(cameras.values()))
    return None


def _with_camera(view: CameraView, hwf: np.ndarray, path: Path, camera: Camera) -> CameraView:
    """``view`` with the COLMAP ``camera`` (of the size and focal length of ``hwf``, the
    poses' h, w, focal) for its intrinsics, scaled to its image as LLFF scales its focal
    length, and its distortion."""
    where = f"{path} camera {camera.camera_id}"
    K, distortion = camera_intrinsics(camera, where)
    (h, w, focal) = hwf
    if (camera.width, camera.height) != (w, h) or not np.isclose(K[0, 0], focal, rtol=1e-6):
        raise IngestError(f"{where}: a {camera.width}x{camera.height} camera of focal length {K[0, 0]:g}, but "
                          f"{view.where} is for {w:g}x{h:g} images of focal length {focal:g}: not the camera of "
                          "the poses; pass `undistort` to import the images as they are, with poses_bounds.npy's")
    K[0] *= view.width / camera.width
    K[1] *= view.height / camera.height
    return dataclasses.replace(view, K=K, distortion=distortion)


def load_poses_bounds(path: Path) -> np.ndarray:
    """The (N, 17) float64 table; IngestError unless finite with N >= 1."""
    if not path.is_file():
        raise IngestError(f"{path}: missing")
    try:
        with open(path, "rb") as f:
            if f.read(6) != b"\x93NUMPY":
                raise IngestError(f"{path}: not a .npy file")
        table = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise IngestError(f"{path}: not a readable .npy array ({e})") from None
    if table.ndim != 2 or table.shape[1] != 17 or table.shape[0] == 0:
        raise IngestError(f"{path}: must be an N x 17 array (3x5 pose, near, far per image), "
                          f"got shape {table.shape}")
    if not np.issubdtype(table.dtype, np.number):
        raise IngestError(f"{path}: must hold numbers, got dtype {table.dtype}")
    return finite(table, str(path), "the poses and bounds")


def list_images(folder: Path) -> list[Path]:
    """The image files LLFF would take from ``folder``, in sorted name order."""
    if not folder.is_dir():
        raise IngestError(f"{folder}: image folder missing")
    return [folder / name for name in sorted(p.name for p in folder.iterdir())
            if name.endswith(IMAGE_SUFFIXES) and (folder / name).is_file()]


def _view(row: np.ndarray, image: Path, where: str) -> CameraView:
    matrix = row[:15].reshape(3, 5)
    llff_R, t, (h, w, focal) = matrix[:, :3], matrix[:, 3], matrix[:, 4]
    R = np.stack([llff_R[:, 1], llff_R[:, 0], -llff_R[:, 2]], axis=1)  # (right, down, forward)
    pose, deviation = pose_from_rt(R, t, where)
    w_pose, h_pose = positive_int(w, where, "hwf width"), positive_int(h, where, "hwf height")
    W, H = image_size(image)
    if abs(H - h_pose * W / w_pose) > 1.0:  # a resize keeps the aspect to within a pixel
        raise IngestError(f"{where}: the image is {W}x{H} but the poses are for {w_pose}x{h_pose} "
                          "images (not a resize of them)")
    if focal <= 0:
        raise IngestError(f"{where}: hwf focal must be positive, got {focal:g}")
    K = pinhole(focal * W / w_pose, focal * H / h_pose, W / 2, H / 2, where, (W, H))
    near = number(row[15], where, "near", 0.0, MAX_COORDINATE, open_low=True)
    far = number(row[16], where, "far", 0.0, MAX_COORDINATE, open_low=True)
    if near > far:
        raise IngestError(f"{where}: bounds must satisfy 0 < near <= far, got near {near:g}, far {far:g}")
    return CameraView(image.name, where, image, K, pose, W, H, deviation, near_far=(near, far))

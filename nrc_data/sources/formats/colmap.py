"""COLMAP sparse models, text (``cameras.txt``, ``images.txt``) or binary (``cameras.bin``,
``images.bin``), per COLMAP's "Output Format" documentation (doc/format.rst) and its reader
(src/colmap/scene/reconstruction_io_binary.cc). ``points3D`` is not read.

Layout: ``ROOT/images/<image name>`` (``image_dir`` names another folder) and ``ROOT/sparse/0/``
(or ``ROOT/sparse/`` directly; ``colmap_model`` N picks ``ROOT/sparse/N``). When a folder holds
both, the binary model is read, as COLMAP itself prefers it.

Transforms applied, and none other (the world stays COLMAP's):

- pose: an image stores world-to-camera ``X_c = R(q) X_w + t``, q = (qw, qx, qy, qz) a Hamilton
  quaternion; ``cam2world = [R^T | -R^T t]``. q is normalised (a |q| off 1 by more than 1e-3
  is refused). COLMAP's camera frame is OpenCV's (x right, y down, z forward): kept.
- pixels: COLMAP puts the upper-left image corner at (0, 0) and the centre of the upper-left
  pixel at (0.5, 0.5) (doc/database.rst, "Keypoints and Descriptors"), the contract's
  convention: fx, fy, cx, cy are copied unchanged.
- distortion: SIMPLE_RADIAL (k), RADIAL (k1, k2) and OPENCV (k1, k2, p1, p2) use OpenCV's
  formulas on normalised coordinates (src/colmap/sensor/models.h), so they become OpenCV's
  (k1, k2, p1, p2, k3) with the missing ones 0; all-zero distortion becomes None.
  ``pixels.undistort_to_pinhole`` removes it. Fisheye and other models are refused where an
  image uses one (a camera no image uses is read and left alone).

Views are sorted by image name (image ids are unordered identifiers): the capture is one
video. Cameras of different sizes are fine (K per view; the import then needs ``resize``).
An image stored at its camera's size resized (``image_dir`` images_2, beside a model of the
full-size images, as mip-NeRF 360 ships them) gets its intrinsics scaled to it (said in the
report); any other image, upright by its EXIF orientation, must have its camera's size
(``pixels`` checks).
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nrc_data.sources.imports import IngestError, IngestOptions

from .checks import MAX_DISTORTION, finite, image_size, number, pinhole, pose_from_rt, positive_int
from .views import CameraView, Distortion, VideoListing

CAPTURE = "a COLMAP project (images/ and sparse/)"
OPTIONS = ("colmap_model", "image_dir")

# model id: (name, number of parameters); the only models imported.
MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
          4: ("OPENCV", 8)}
MODEL_IDS = {name: (model_id, n) for model_id, (name, n) in MODELS.items()}
# COLMAP's other models (src/colmap/camera/models.h), read so that a model listing one that no
# image uses still imports; an image that uses one is refused.
OTHER_MODELS = {5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
                9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}
READ_MODELS = {**MODELS, **OTHER_MODELS}
READ_MODEL_IDS = {name: (model_id, n) for model_id, (name, n) in READ_MODELS.items()}
UNKNOWN_MODELS = {11: "RAD_TAN_THIN_PRISM_FISHEYE"}  # named in the refusal; their params are not read here


@dataclass(frozen=True)
class Camera:
    """One cameras.* entry: ``params`` as COLMAP orders them for ``model``."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class Image:
    """One images.* entry: world-to-camera quaternion (qw, qx, qy, qz) and translation."""

    image_id: int
    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]
    camera_id: int
    name: str


@dataclass
class ColmapModel:
    """A read model: its views (sorted by name), those whose image is missing (one line each),
    the folder and which format was read."""

    views: list[CameraView]
    missing: list[str]
    model_dir: Path
    binary: bool


def videos_of(path: Path) -> list[Path] | None:
    return [path] if (path / "sparse").is_dir() else None


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    model = read_colmap(path, options.colmap_model, options.image_dir or "images")
    views, scaled = zip(*(scaled_to_image(v) for v in model.views)) if model.views else ((), ())
    notes = [f"scaled {sum(scaled)} camera(s) to their images' size (a downscaled image folder: fx, cx by "
             "the width's ratio, fy, cy by the height's)"] if any(scaled) else []
    return VideoListing(list(views), model.missing, notes=notes)


def scaled_to_image(view: CameraView) -> tuple[CameraView, bool]:
    """The view with its intrinsics scaled to its image's stored size where that is its
    camera's resized (the aspect kept to within a pixel: mip-NeRF 360's ``images_2``, beside a
    model of the full-size images), and whether it was; any other size is left for ``pixels``
    to refuse. Continuous pixel coordinates with (0, 0) at the corner scale exactly."""
    W, H = image_size(view.image)
    if (W, H) == (view.width, view.height) or abs(H - view.height * W / view.width) > 1.0:
        return view, False
    K = view.K.copy()
    K[0] *= W / view.width
    K[1] *= H / view.height
    return dataclasses.replace(view, K=K, width=W, height=H), True


def read_colmap(root: Path, model: int | None = None, images: str = "images",
                fmt: str = "auto") -> ColmapModel:
    """Read the COLMAP capture at ``root``; ``fmt`` is "auto", "binary" or "text"."""
    root = Path(root)
    model_dir, binary = locate_model(root, model, fmt)
    if binary:
        cameras = read_cameras_binary(model_dir / "cameras.bin")
        entries = read_images_binary(model_dir / "images.bin")
    else:
        cameras = read_cameras_text(model_dir / "cameras.txt")
        entries = read_images_text(model_dir / "images.txt")
    images_file = model_dir / ("images.bin" if binary else "images.txt")
    if not entries:
        raise IngestError(f"{images_file}: lists no images")
    views = [_view(entry, cameras, root / images, images_file) for entry in entries]
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise IngestError(f"{images_file}: image name {duplicate!r} is listed more than once")
    views.sort(key=lambda v: v.name)
    missing = [f"{v.where}: {v.image} missing" for v in views if not v.image.is_file()]
    return ColmapModel([v for v in views if v.image.is_file()], missing, model_dir, binary)


def locate_model(root: Path, model: int | None, fmt: str = "auto") -> tuple[Path, bool]:
    """The model folder and whether to read it as binary."""
    if fmt not in ("auto", "binary", "text"):
        raise IngestError(f"{root}: fmt must be auto, binary or text, got {fmt!r}")
    if model is not None:
        folder = root / "sparse" / str(model)
    else:
        folder = root / "sparse" / "0" if (root / "sparse" / "0").is_dir() else root / "sparse"
    has_bin = (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file()
    has_txt = (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file()
    if fmt != "text" and has_bin:
        return folder, True
    if fmt != "binary" and has_txt:
        return folder, False
    wanted = {"auto": "cameras.bin + images.bin or cameras.txt + images.txt",
              "binary": "cameras.bin + images.bin", "text": "cameras.txt + images.txt"}[fmt]
    raise IngestError(f"{folder}: no COLMAP model there ({wanted} missing)")


def _view(entry: Image, cameras: dict[int, Camera], image_dir: Path, images_file: Path) -> CameraView:
    where = f"{images_file} image {entry.image_id} ({entry.name})"
    camera = cameras.get(entry.camera_id)
    if camera is None:
        cameras_file = images_file.with_name("cameras" + images_file.suffix)
        raise IngestError(f"{where}: refers to camera {entry.camera_id}, which {cameras_file.name} does not hold")
    K, distortion = camera_intrinsics(camera, where)
    pose, deviation = cam2world_from_qt(entry.qvec, entry.tvec, where)
    return CameraView(entry.name, where, image_dir / entry.name, K, pose, camera.width, camera.height, deviation,
                      distortion)


def camera_intrinsics(camera: Camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    """``intrinsics`` of the camera an image (``where``) uses; IngestError for a model not imported."""
    if camera.model not in MODEL_IDS:
        raise IngestError(f"{where}: its camera {camera.camera_id} is a {camera.model}, which is not supported "
                          f"(only {', '.join(MODEL_IDS)})")
    return intrinsics(camera, where)  # already checked as the camera was read


def intrinsics(camera: Camera, where: str) -> tuple[np.ndarray, Distortion | None]:
    """K (3, 3) in the contract's pixels (= COLMAP's) and the distortion still in the image."""
    p = finite(camera.params, where, "params")
    name, size = camera.model, (camera.width, camera.height)
    if name in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):  # one focal length: f, cx, cy, ...
        K = pinhole(p[0], p[0], p[1], p[2], where, size)
    else:
        K = pinhole(p[0], p[1], p[2], p[3], where, size)
    if name in ("SIMPLE_PINHOLE", "PINHOLE"):
        k1k2p1p2 = []
    elif name in ("SIMPLE_RADIAL", "RADIAL"):
        k1k2p1p2 = list(p[3:])  # k, or k1 k2
    else:  # OPENCV
        k1k2p1p2 = list(p[4:8])
    coeffs = np.zeros(5)
    coeffs[:len(k1k2p1p2)] = [number(k, where, "a distortion parameter", -MAX_DISTORTION, MAX_DISTORTION)
                              for k in k1k2p1p2]
    return K, (Distortion(name, coeffs) if coeffs.any() else None)


def cam2world_from_qt(qvec, tvec, where: str) -> tuple[np.ndarray, float]:
    """((4, 4) cam2world, deviation) from COLMAP's world-to-camera quaternion (qw, qx, qy, qz) and t."""
    q = finite(qvec, where, "the quaternion")
    t = finite(tvec, where, "the translation")
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:
        raise IngestError(f"{where}: the quaternion must have unit length, got |q| = {norm:g}")
    w, x, y, z = q / norm
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return pose_from_rt(R.T, -R.T @ t, where)


# --- text model ---------------------------------------------------------------------------

def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, text) of every line; comments and blanks are the caller's."""
    try:
        return list(enumerate(path.read_text(encoding="utf-8").splitlines(), start=1))
    except FileNotFoundError:
        raise IngestError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError) as e:
        raise IngestError(f"{path}: cannot read it as text ({e})") from None


def _skip(text: str) -> bool:
    stripped = text.strip()
    return not stripped or stripped.startswith("#")


def read_cameras_text(path: Path) -> dict[int, Camera]:
    """cameras.txt: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`` per line."""
    cameras: dict[int, Camera] = {}
    for line_no, text in _data_lines(path):
        if _skip(text):
            continue
        where = f"{path} line {line_no}"
        tokens = text.split()
        if len(tokens) < 4:
            raise IngestError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {text.strip()!r}")
        camera_id = _int_token(tokens[0], where, "CAMERA_ID")
        model = tokens[1]
        if model not in READ_MODEL_IDS:
            raise IngestError(f"{where}: camera model {model} is not supported "
                              f"(only {', '.join(MODEL_IDS)})")
        n = READ_MODEL_IDS[model][1]
        if len(tokens) != 4 + n:
            raise IngestError(f"{where}: {model} takes {n} params, got {len(tokens) - 4}")
        width = positive_int(tokens[2], where, "WIDTH")
        height = positive_int(tokens[3], where, "HEIGHT")
        params = tuple(_float_token(v, where, "params") for v in tokens[4:])
        _add_camera(cameras, Camera(camera_id, model, width, height, params), where)
    return cameras


def read_images_text(path: Path) -> list[Image]:
    """images.txt: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` and
    the POINTS2D line (X Y POINT3D_ID triples, possibly empty)."""
    lines = _data_lines(path)
    entries: list[Image] = []
    i = 0
    while i < len(lines):
        line_no, text = lines[i]
        if _skip(text):
            i += 1
            continue
        where = f"{path} line {line_no}"
        tokens = text.split()
        if len(tokens) < 10:
            raise IngestError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                              f"got {len(tokens)} value(s)")
        values = [_float_token(v, where, "the pose") for v in tokens[1:8]]
        entries.append(Image(_int_token(tokens[0], where, "IMAGE_ID"), tuple(values[:4]), tuple(values[4:]),
                             _int_token(tokens[8], where, "CAMERA_ID"), " ".join(tokens[9:])))
        points = lines[i + 1][1].split() if i + 1 < len(lines) else []
        if len(points) % 3:  # most likely the second line is missing and this is the next image
            raise IngestError(f"{path} line {line_no + 1}: expected the POINTS2D line (X Y POINT3D_ID "
                              f"triples) of image {tokens[0]}, got {len(points)} value(s)")
        i += 2
    _check_unique_ids(entries, path)
    return entries


def _int_token(token: str, where: str, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise IngestError(f"{where}: {what} must be an integer, got {token!r}") from None


def _float_token(token: str, where: str, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise IngestError(f"{where}: {what} must be numbers, got {token!r}") from None
    if not np.isfinite(value):
        raise IngestError(f"{where}: {what} must be finite, got {token!r}")
    return value


def _add_camera(cameras: dict[int, Camera], camera: Camera, where: str) -> None:
    if camera.model in MODEL_IDS:  # refuse bad params where they are written (another model's: where used)
        intrinsics(camera, where)
    if camera.camera_id in cameras:
        raise IngestError(f"{where}: this camera id is defined twice")
    cameras[camera.camera_id] = camera


def _check_unique_ids(entries: list[Image], path: Path) -> None:
    seen: set[int] = set()
    for entry in entries:
        if entry.image_id in seen:
            raise IngestError(f"{path}: image id {entry.image_id} is listed twice")
        seen.add(entry.image_id)


# --- binary model -------------------------------------------------------------------------

class _Reader:
    """Little-endian reads from a whole file, a truncation naming the file and the field."""

    def __init__(self, path: Path):
        try:
            self.data = path.read_bytes()
        except FileNotFoundError:
            raise IngestError(f"{path}: missing") from None
        except OSError as e:
            raise IngestError(f"{path}: cannot read it ({e.strerror or e})") from None
        self.path, self.offset = path, 0

    def take(self, size: int, what: str) -> bytes:
        if size > len(self.data) - self.offset:
            raise IngestError(f"{self.path}: truncated at byte {len(self.data)} (reading {what}, "
                              f"{size} byte(s) from byte {self.offset})")
        chunk = self.data[self.offset:self.offset + size]
        self.offset += size
        return chunk

    def unpack(self, fmt: str, what: str) -> tuple:
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt), what))

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise IngestError(f"{self.path}: truncated at byte {len(self.data)} (reading {what}: "
                              "no terminating NUL)")
        raw = self.take(end + 1 - self.offset, what)[:-1]
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise IngestError(f"{self.path}: {what} at byte {self.offset - len(raw) - 1} is not UTF-8") from None

    def finish(self) -> None:
        if self.offset != len(self.data):
            raise IngestError(f"{self.path}: {len(self.data) - self.offset} byte(s) after the last entry "
                              "(not a COLMAP binary model, or a count is wrong)")


def read_cameras_binary(path: Path) -> dict[int, Camera]:
    """cameras.bin: uint64 count, then per camera uint32 camera_id (COLMAP's camera_t; the same
    bytes as int32 for ids < 2^31), int32 model_id, uint64 width, uint64 height, float64 params[]."""
    reader = _Reader(path)
    (count,) = reader.unpack("Q", "the camera count")
    cameras: dict[int, Camera] = {}
    for i in range(count):
        camera_id, model_id, width, height = reader.unpack("IiQQ", f"camera {i + 1} of {count}")
        where = f"{path} camera {camera_id}"
        if model_id not in READ_MODELS:  # its params' count unknown: the rest of the file cannot be read
            name = UNKNOWN_MODELS.get(model_id, f"id {model_id}")
            raise IngestError(f"{where}: camera model {name} is not supported "
                              f"(only {', '.join(MODEL_IDS)})")
        name, n = READ_MODELS[model_id]
        params = reader.unpack(f"{n}d", f"camera {camera_id}'s {n} params")
        _add_camera(cameras, Camera(camera_id, name, positive_int(width, where, "width"),
                                    positive_int(height, where, "height"), params), where)
    reader.finish()
    return cameras


def read_images_binary(path: Path) -> list[Image]:
    """images.bin: uint64 count, then per image uint32 image_id, float64 qvec[4], float64
    tvec[3], uint32 camera_id, NUL-terminated name, uint64 num_points2D, then num_points2D x
    (float64 x, float64 y, int64 point3D_id), which are skipped."""
    reader = _Reader(path)
    (count,) = reader.unpack("Q", "the image count")
    entries: list[Image] = []
    for i in range(count):
        what = f"image {i + 1} of {count}"
        image_id, *pose, camera_id = reader.unpack("I7dI", what)
        name = reader.name(f"{what}'s name")
        (num_points,) = reader.unpack("Q", f"{what}'s point count")
        reader.take(num_points * 24, f"{what}'s {num_points} points")
        entries.append(Image(image_id, tuple(pose[:4]), tuple(pose[4:]), camera_id, name))
    reader.finish()
    _check_unique_ids(entries, path)
    return entries

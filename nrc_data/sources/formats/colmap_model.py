"""COLMAP's model files as COLMAP writes them, text (``cameras.txt``, ``images.txt``, and from
COLMAP 3.12 on ``rigs.txt``, ``frames.txt``) or binary (the same as ``.bin``), per its "Output
Format" documentation (doc/format.rst) and its reader and writer
(src/colmap/scene/reconstruction_io_binary.cc, reconstruction_io_text.cc). Each entry is read
as written (``colmap`` makes views of them); every error is one line naming the file and the
line, entry or byte. ``points3D`` is not read.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from nrc_data.sources.imports import IngestError

from .checks import positive_int
from .colmap_cameras import BY_ID, BY_NAME, IMPORTED, Camera, intrinsics


@dataclass(frozen=True)
class Image:
    """One images.* entry: world-to-camera quaternion (qw, qx, qy, qz) and translation."""

    image_id: int
    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]
    camera_id: int
    name: str


Pose = tuple[tuple[float, float, float, float], tuple[float, float, float]]  # quaternion (qw, qx, qy, qz), t
Sensor = tuple[str, int]  # (type, id): ("CAMERA", a camera id), ("IMU", ...)
SENSOR_TYPES = {0: "CAMERA", 1: "IMU"}  # COLMAP's SensorType: its ids in binary files, its names in text


@dataclass(frozen=True)
class Rig:
    """One rigs.* entry (COLMAP 3.12 on): its sensors, the reference sensor first (it defines the
    rig's frame), each with its sensor_from_rig pose, None for the reference and where COLMAP
    does not know it."""

    rig_id: int
    sensors: dict[Sensor, Pose | None]


@dataclass(frozen=True)
class Frame:
    """One frames.* entry: a rig's pose at one instant, rig_from_world, and its data: (sensor,
    data id) pairs, a camera's data id being an image id."""

    frame_id: int
    rig_id: int
    rig_from_world: Pose
    data: tuple[tuple[Sensor, int], ...]


@dataclass
class Model:
    """A model folder's files read: rigs and frames None where it has none (before COLMAP 3.12:
    each image is posed by its own entry)."""

    folder: Path
    binary: bool
    cameras: dict[int, Camera]
    images: list[Image]
    rigs: dict[int, Rig] | None
    frames: dict[int, Frame] | None

    def path(self, name: str) -> Path:
        """The file of ``name`` ("images", "frames", ...) in the format read."""
        return self.folder / f"{name}.{'bin' if self.binary else 'txt'}"


def read_model(folder: Path, binary: bool) -> Model:
    """The model in ``folder``, binary or text: cameras and images, and rigs and frames where
    there (COLMAP writes both or neither)."""
    ext = "bin" if binary else "txt"
    cameras = (read_cameras_binary if binary else read_cameras_text)(folder / f"cameras.{ext}")
    images = (read_images_binary if binary else read_images_text)(folder / f"images.{ext}")
    rigs_path, frames_path = folder / f"rigs.{ext}", folder / f"frames.{ext}"
    if rigs_path.is_file() != frames_path.is_file():
        there, absent = (rigs_path, frames_path) if rigs_path.is_file() else (frames_path, rigs_path)
        raise IngestError(f"{there}: {absent.name} is missing, which COLMAP writes with it (an image's pose is its "
                          "frame's rig pose and its camera's pose in the rig)")
    if not rigs_path.is_file():
        return Model(folder, binary, cameras, images, None, None)
    rigs = _read_entries(rigs_path, binary, "rig", _read_rig, lambda r: r.rig_id)
    frames = _read_entries(frames_path, binary, "frame", _read_frame, lambda f: f.frame_id)
    return Model(folder, binary, cameras, images, rigs, frames)


def _read_entries(path: Path, binary: bool, kind: str, parse, key) -> dict:
    """{id: entry} of a rigs or frames file: one entry a line (text), or a uint64 count and
    the entries (binary), each read by ``parse(source, what)`` from a ``_Reader`` or a line's
    ``_Tokens``, which give the same fields in the same order."""
    entries: dict = {}

    def add(entry, where: str) -> None:
        if key(entry) in entries:
            raise IngestError(f"{where}: {kind} id {key(entry)} is listed twice")
        entries[key(entry)] = entry

    if binary:
        reader = _Reader(path)
        (count,) = reader.unpack("Q", f"the {kind} count")
        for i in range(count):
            add(parse(reader, f"{kind} {i + 1} of {count}"), f"{path} {kind} {i + 1}")
        reader.finish()
        return entries
    for line_no, text in _data_lines(path):
        if not _skip(text):
            tokens = _Tokens(text, f"{path} line {line_no}")
            add(parse(tokens, f"the {kind}"), tokens.where)
            tokens.finish()
    return entries


def _read_rig(source, what: str) -> Rig:
    """``RIG_ID NUM_SENSORS [REF_SENSOR_TYPE REF_SENSOR_ID] (SENSOR_TYPE SENSOR_ID HAS_POSE
    [QW QX QY QZ TX TY TZ])...`` (src/colmap/scene/reconstruction_io_*.cc: uint32 ids and
    count, int32 types, uint8 HAS_POSE in binary)."""
    rig_id, count = source.unpack("II", f"{what}'s RIG_ID and NUM_SENSORS")
    sensors: dict[Sensor, Pose | None] = {}
    for k in range(count):
        sensor = _sensor(source, f"{what}'s sensor {k + 1}")
        if k == 0:
            sensors[sensor] = None  # the reference: the rig's own frame
            continue
        (has_pose,) = source.unpack("B", f"{what}'s sensor {k + 1}'s HAS_POSE")
        if has_pose not in (0, 1):
            raise IngestError(f"{source.where}: {what}'s sensor {k + 1}'s HAS_POSE must be 0 or 1, got {has_pose}")
        sensors[sensor] = _pose(source, f"{what}'s sensor {k + 1}'s sensor_from_rig") if has_pose else None
    return Rig(rig_id, sensors)


def _read_frame(source, what: str) -> Frame:
    """``FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS (SENSOR_TYPE SENSOR_ID DATA_ID)...``
    (binary: uint32 ids and count, int32 types, uint64 data ids)."""
    frame_id, rig_id = source.unpack("II", f"{what}'s FRAME_ID and RIG_ID")
    pose = _pose(source, f"{what}'s RIG_FROM_WORLD")
    (count,) = source.unpack("I", f"{what}'s NUM_DATA_IDS")
    data = tuple((_sensor(source, f"{what}'s data {k + 1}"), source.unpack("Q", f"{what}'s data {k + 1}'s DATA_ID")[0])
                 for k in range(count))
    return Frame(frame_id, rig_id, pose, data)


def _sensor(source, what: str) -> Sensor:
    kind = source.sensor_type(f"{what}'s type")
    return kind, source.unpack("I", f"{what}'s id")[0]


def _pose(source, what: str) -> Pose:
    values = source.unpack("7d", what)
    return tuple(values[:4]), tuple(values[4:])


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
        if model not in BY_NAME:
            raise IngestError(f"{where}: camera model {model} is unknown (not one of COLMAP 4's; imported: "
                              f"{', '.join(IMPORTED)})")
        n = len(BY_NAME[model].params)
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
    entries: list[Image] = []
    for line_no, text, points_text in _image_lines(path):
        where = f"{path} line {line_no}"
        tokens = text.split()
        if len(tokens) < 10:
            raise IngestError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                              f"got {len(tokens)} value(s)")
        values = [_float_token(v, where, "the pose") for v in tokens[1:8]]
        entries.append(Image(_int_token(tokens[0], where, "IMAGE_ID"), tuple(values[:4]), tuple(values[4:]),
                             _int_token(tokens[8], where, "CAMERA_ID"), " ".join(tokens[9:])))
        points = points_text.split()
        if len(points) % 3:  # most likely the second line is missing and this is the next image
            raise IngestError(f"{path} line {line_no + 1}: expected the POINTS2D line (X Y POINT3D_ID "
                              f"triples) of image {tokens[0]}, got {len(points)} value(s)")
    _check_unique_ids(entries, path)
    return entries


def _image_lines(path: Path) -> Iterator[tuple[int, str, str]]:
    """(line number, image line, the POINTS2D line after it) of each image of images.txt: the
    comments and blank lines before an image line are passed over, the line after it is its
    POINTS2D line even where blank (no points)."""
    lines = _data_lines(path)
    i = 0
    while i < len(lines):
        line_no, text = lines[i]
        if _skip(text):
            i += 1
            continue
        yield line_no, text, lines[i + 1][1] if i + 1 < len(lines) else ""
        i += 2


def count_images(model_dir: Path, binary: bool) -> int:
    """How many images (COLMAP writes the registered ones) the model in ``model_dir`` holds, without
    reading them: images.bin's count, or images.txt's image lines."""
    if binary:
        return _Reader(model_dir / "images.bin", size=8).unpack("Q", "the image count")[0]
    return sum(1 for _ in _image_lines(model_dir / "images.txt"))


class _Tokens:
    """The values of one text line, read in order as ``_Reader`` reads a binary file's (the
    same ``unpack`` formats: integers I i Q B, floats d), running out naming the line."""

    def __init__(self, text: str, where: str):
        self.tokens, self.where, self.i = text.split(), where, 0

    def _next(self, what: str) -> str:
        if self.i >= len(self.tokens):
            raise IngestError(f"{self.where}: the line ends before {what}")
        self.i += 1
        return self.tokens[self.i - 1]

    def unpack(self, fmt: str, what: str) -> tuple:
        values = []
        for code in "".join(c * int(n or 1) for n, c in re.findall(r"(\d*)([IiQBd])", fmt)):
            token = self._next(what)
            if code == "d":
                values.append(_float_token(token, self.where, what))
                continue
            value = _int_token(token, self.where, what)
            if code != "i" and value < 0:
                raise IngestError(f"{self.where}: {what} must be at least 0, got {value}")
            values.append(value)
        return tuple(values)

    def sensor_type(self, what: str) -> str:
        token = self._next(what)
        if token not in SENSOR_TYPES.values():
            raise IngestError(f"{self.where}: {what} must be {' or '.join(SENSOR_TYPES.values())}, got {token!r}")
        return token

    def finish(self) -> None:
        if self.i != len(self.tokens):
            raise IngestError(f"{self.where}: {len(self.tokens) - self.i} value(s) after the last one expected")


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
    if BY_NAME[camera.model].lens is not None:  # refuse bad params where they are written (another model's: where used)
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
    """Little-endian reads from a whole file (or its first ``size`` bytes), a truncation naming
    the file and the field."""

    def __init__(self, path: Path, size: int = -1):
        try:
            with open(path, "rb") as f:
                self.data = f.read(size)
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

    @property
    def where(self) -> str:
        return str(self.path)

    def sensor_type(self, what: str) -> str:
        (value,) = self.unpack("i", what)
        if value not in SENSOR_TYPES:
            raise IngestError(f"{self.path}: {what} must be {' or '.join(f'{v} ({k})' for k, v in SENSOR_TYPES.items())}"
                              f", got {value}")
        return SENSOR_TYPES[value]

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
        if model_id not in BY_ID:  # its params' count unknown: the rest of the file cannot be read
            raise IngestError(f"{where}: camera model id {model_id} is unknown (COLMAP 4's are 0 to {max(BY_ID)}; "
                              f"imported: {', '.join(IMPORTED)})")
        name, n = BY_ID[model_id].name, len(BY_ID[model_id].params)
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

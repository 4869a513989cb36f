"""What every importer shares: its options, the report of what an import dropped or repaired,
checked source frames, resizing, and the frames of a scene's videos as contract frames."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from nrc_data.contract.fields import DEPTH, INST, MAX_FRAMES_PER_VIDEO, RGB
from nrc_data.contract.records import Frame, depth_range_loss, frame_record
from nrc_data.geometry.camera import ORTHONORMAL, check_pinhole
from nrc_data.run.errors import MAX_COUNT, ConfigError, DatasetError
from nrc_data.run.typed import check_ranges
from nrc_data.sources.collect import CollectConfig


class IngestError(DatasetError):
    """A source that cannot be imported; the message names the file (and frame)."""


class MissingFile(IngestError):
    """A source frame lacking a file it needs: an error, or a skip with `skip_missing`."""


class BadImage(IngestError):
    """An image, depth or label file that does not decode whole: an error, or a skip with `skip_bad`."""


# A frame losing more than this share of its valid depths to the 16-bit millimetre range is
# refused: a wrong depth unit loses (nearly) all of every frame's, while a right one loses at
# most the odd reading past 65.535 m, which is dropped and counted.
MAX_DEPTH_LOSS = 0.5

FIRST_FEW = 3  # frames a report names of each kind it skipped

FRAME_ORDERS = ("natural", "sorted")  # `frame_order`'s values (see formats/order.py)

# The repair to the nearest rotation is said where some pose's max |R^T R - I| exceeds this: it
# turns rays by at most ~1.5 times the deviation, so below it no point moves by more than 0.15
# px at a focal length of 1000 px (poses written to 7 digits, off by 1e-6, were said as repaired).
VISIBLE_DEVIATION = 1e-4


@dataclass
class Skips:
    """Frames skipped for one reason: how many, and the first few as the errors that skipped them."""

    count: int = 0
    first: list[str] = field(default_factory=list)

    def add(self, message: str) -> None:
        self.count += 1
        if len(self.first) < FIRST_FEW:
            self.first.append(message)

    def merge(self, other: "Skips") -> None:
        self.count += other.count
        self.first = (self.first + other.first)[:FIRST_FEW]


@dataclass
class ImportReport:
    """What an import left out, repaired or transformed, for the command to say. Each scene's
    job fills one; the scenes' reports are merged (``merge``) in scene order."""

    missing: Skips = field(default_factory=Skips)
    """frames skipped for a missing file (`skip_missing`)"""
    bad: Skips = field(default_factory=Skips)
    """frames skipped for a file that does not decode (`skip_bad`)"""
    lost: Skips = field(default_factory=Skips)
    """frames skipped for a pose the source marks lost (ScanNet's -inf)"""
    depth_invalid: int = 0
    """depth values the source means as "no depth" (`depth_invalid`, 65535 by default), stored as 0"""
    depth_invalid_frames: int = 0
    depth_dropped: int = 0
    """valid source depths the 16-bit millimetre range cannot hold, stored as 0 (no depth)"""
    depth_dropped_frames: int = 0
    orthonormalised: int = 0
    """poses whose rotation was replaced by the nearest rotation"""
    largest_deviation: float = 0.0
    """the largest max |R^T R - I| of a source pose"""
    largest_deviation_frame: str = ""
    oriented: int = 0
    """images turned upright by their EXIF orientation"""
    undistorted: int = 0
    """images (and their maps) undistorted to pinhole"""
    largest_unseen: float = 0.0
    """the largest share of an undistorted image without source pixels (black)"""
    resampled: int = 0
    """colour images resampled onto their depth camera's grid (ScanNet)"""
    notes: list[str] = field(default_factory=list)
    """transforms applied to every frame of a source, said once each"""

    def pose(self, deviation: float, name: str) -> None:
        """Count a source pose whose rotation was off orthonormal by ``deviation``."""
        if deviation > ORTHONORMAL:
            self.orthonormalised += 1
        if deviation > self.largest_deviation:
            self.largest_deviation, self.largest_deviation_frame = deviation, name

    def note(self, line: str) -> None:
        if line not in self.notes:
            self.notes.append(line)

    def merge(self, other: "ImportReport") -> "ImportReport":
        for f in fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if isinstance(mine, Skips):
                mine.merge(theirs)
            elif f.name == "notes":
                for line in theirs:
                    self.note(line)
            elif f.name in ("largest_deviation", "largest_unseen", "largest_deviation_frame"):
                continue
            else:
                setattr(self, f.name, mine + theirs)
        if other.largest_deviation > self.largest_deviation:
            self.largest_deviation, self.largest_deviation_frame = other.largest_deviation, other.largest_deviation_frame
        self.largest_unseen = max(self.largest_unseen, other.largest_unseen)
        return self

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = {"count": value.count, "first": value.first} if isinstance(value, Skips) else value
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "ImportReport":
        return cls(**{k: Skips(**v) if isinstance(getattr(cls(), k), Skips) else v for k, v in data.items()})

    def dropped(self) -> dict[str, int]:
        """The counts a manifest's sources keep: frames and depth values left out."""
        return {"frames_missing": self.missing.count, "frames_bad": self.bad.count, "frames_lost": self.lost.count,
                "depth_invalid": self.depth_invalid, "depth_out_of_range": self.depth_dropped}

    def lines(self) -> list[str]:
        """One line per kind of thing left out, repaired or transformed (none when nothing was)."""
        out = []
        for skips, why in ((self.missing, "missing a file"), (self.bad, "whose file does not decode"),
                           (self.lost, "with a lost pose")):
            if skips.count:
                out.append(f"skipped {skips.count} frame(s) {why}, first: {'; '.join(skips.first)}")
        if self.depth_invalid:
            out.append(f"dropped {self.depth_invalid} depth value(s) in {self.depth_invalid_frames} frame(s) that the "
                       "source means as no depth (`depth_invalid`), stored as 0 = no depth")
        if self.depth_dropped:
            out.append(f"dropped {self.depth_dropped} depth value(s) in {self.depth_dropped_frames} frame(s): "
                       "beyond the 16-bit millimetre range (0.5 mm to 65.535 m), stored as 0 = no depth")
        if self.orthonormalised and self.largest_deviation > VISIBLE_DEVIATION:
            out.append(f"orthonormalised {self.orthonormalised} pose(s) to the nearest rotation; largest deviation of "
                       f"R^T R from identity {self.largest_deviation:.1e} ({self.largest_deviation_frame})")
        if self.oriented:
            out.append(f"turned {self.oriented} image(s) upright by their EXIF orientation")
        if self.undistorted:
            out.append(f"undistorted {self.undistorted} image(s) to pinhole; at most {100 * self.largest_unseen:.1f}% "
                       "of an image had no source pixel (black)")
        if self.resampled:
            out.append(f"resampled {self.resampled} colour image(s) onto the depth camera's grid")
        return out + self.notes


@dataclass
class SourceFrame:
    """One imported frame before writing: rgb (H, W, 3) uint8, depth (H, W) metres or None,
    inst (H, W) uint16 instance ids (0 = none) or None with ``instances`` {"<id>": {class_id,
    class_name}}; ``source`` is its file as its video names it, ``near_far`` the source's
    z-depth bounds (dataset units)."""

    name: str  # how messages name it
    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray  # (3, 3)
    cam2world: np.ndarray  # (4, 4) OpenCV
    inst: np.ndarray | None = None
    instances: dict | None = None
    source: str | None = None
    near_far: tuple[float, float] | None = None


@dataclass(frozen=True)
class IngestOptions:
    """How ``nrc-data ingest`` imports a source; each format reads the options it has a use for."""

    resize: tuple[int, int] | None = None
    """scale images (and intrinsics) to W x H

    (W, H); None: as they are."""
    skip_missing: bool = False
    """skip (and count) frames missing their image, depth or pose file, or (rgbd-folder) whose pose
    is invalid

    False: refuse them."""
    skip_bad: bool = False
    """skip (and count) frames whose image, depth or label file does not decode whole (truncated,
    corrupt)

    False: refuse them."""
    depth_scale: float | None = None
    """metres per depth unit; overrides the source's own (transforms.json's
    depth_unit_scale_factor; default 0.001, millimetres)

    None: the source's own; in (0, 1000]"""
    depth_invalid: tuple[int, ...] = (65535,)
    """depth values meaning no depth besides 0 (none: only 0)

    16-bit PNG sensors write 65535; such values are dropped and counted; each in [1, 65535]
    (16-bit PNG values)"""
    scale: float = 1.0
    """multiply the world (camera centres, depth, near/far) by S; recorded in the manifest

    1: the source's world as it is; in [1e-6, 1e6]"""
    intrinsics: Path | None = None
    """rgbd-folder: a 3x3 (or 4x4) matrix file

    ScanNet's is 4x4; it holds the intrinsics of every frame."""
    fx: float | None = None
    """rgbd-folder, without an intrinsics file: focal lengths and principal point, in pixels (fx,
    fy, cx, cy)"""
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    colmap_model: int | None = None
    """colmap: read sparse/N (default: the sparse/N with the most images, else sparse/)

    in [0, MAX_COUNT]"""
    image_dir: str | None = None
    """colmap, llff: the images' folder in each capture (llff: images_4 for the 4x downscaled ones;
    default: images)"""
    frame_order: str | None = None
    """idr, llff: the order the cameras follow where the images' names are not zero-padded: natural
    (2.png before 10.png) or sorted (10.png before 2.png, as the formats' own tools list them);
    unset, such a capture is refused

    The formats match cameras to the image files by position; natural orders by the numbers in
    the names, sorted by name as text."""
    undistort: bool = True
    """llff: take the camera of the capture's COLMAP model (sparse/0/cameras.bin or .txt) where it
    has one and undo its distortion, as colmap does; False: the images as they are, with
    poses_bounds.npy's pinhole camera"""
    splits: Path | None = None
    """nyu: the official splits.mat: import its test images alone (testNdxs, NYU's 654)"""
    class_map: Path | None = None
    """nyu: group the file's class names: classMapping40.mat (the common 40 classes) or a JSON object
    {name: group}; None: each of the file's names a class"""
    videos_per_scene: int = CollectConfig.videos_per_scene
    """ai2thor: videos per scene

    As collect's, with its range."""
    actions: int = CollectConfig.actions
    """ai2thor: actions (= frames) per video"""
    resolution: int = CollectConfig.resolution
    """ai2thor: image width and height"""
    fov: float = CollectConfig.fov
    """ai2thor: vertical field of view, degrees"""
    seed: int = CollectConfig.seed
    """ai2thor: planner seed"""

    def __post_init__(self):
        check_ranges(self)  # the ranges the docstrings state; below, what a range cannot say
        if self.frame_order not in (None, *FRAME_ORDERS):
            raise ConfigError("frame_order", f"must be {' or '.join(FRAME_ORDERS)}, got {self.frame_order!r}")
        CollectConfig(videos_per_scene=self.videos_per_scene, actions=self.actions, resolution=self.resolution,
                      seed=self.seed)  # ai2thor's counts: collect's ranges


def parse_size(text: str | None) -> tuple[int, int] | None:
    """``"WxH"`` to (W, H)."""
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError("resize", f"must look like 320x240, got {text!r}") from None
    if w < 8 or h < 8 or w > 4096 or h > 4096:
        raise ConfigError("resize", f"must be between 8x8 and 4096x4096, got {text!r}")
    return w, h


def parse_values(text: str) -> tuple[int, ...]:
    """``"65535,32001"`` to (65535, 32001); ``"none"`` to ()."""
    if text.strip().lower() == "none":
        return ()
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError("depth_invalid", f"must be integers separated by commas (or none), got {text!r}") from None


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(3, 3) K of the same camera on a grid resized by (sx, sy): pixel edges stay put, so fx and
    cx scale by sx, fy and cy by sy (the contract's pixel-centre convention)."""
    K = np.array(K, np.float64)
    K[0, 0], K[0, 2], K[1, 1], K[1, 2] = K[0, 0] * sx, K[0, 2] * sx, K[1, 1] * sy, K[1, 2] * sy
    return K


def resize_frame(frame: SourceFrame, size: tuple[int, int] | None) -> SourceFrame:
    """Scale image and intrinsics together (``scaled_intrinsics``). Depth and instance ids:
    nearest neighbour, from whatever size they have (a depth map registered to the image at
    another resolution, ``to_frames`` checks)."""
    if size is None:
        return frame
    h, w = frame.rgb.shape[:2]
    W, H = size
    sx, sy = W / w, H / h
    K = scaled_intrinsics(frame.K, sx, sy)
    rgb = cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)

    def nearest(m):  # INTER_NEAREST_EXACT samples at pixel centres (plain INTER_NEAREST is shifted by up
        # to (scale - 1) / 2 pixels); depths and ids are never blended.
        return None if m is None else cv2.resize(m, size, interpolation=cv2.INTER_NEAREST_EXACT)

    return SourceFrame(frame.name, rgb, nearest(frame.depth), K, frame.cam2world, nearest(frame.inst),
                       frame.instances, frame.source, frame.near_far)


def to_frames(sources: Iterable[SourceFrame], scene: int, video: int, size: tuple[int, int] | None,
              report: ImportReport) -> Iterator[Frame]:
    """Contract frames of one video (t in order) of one image size; depth the 16-bit range
    cannot hold is counted in ``report`` (IngestError past MAX_DEPTH_LOSS of a frame)."""
    shape = None
    for t, src in enumerate(sources):
        if t >= MAX_FRAMES_PER_VIDEO:
            raise IngestError(f"{src.name}: a video holds at most {MAX_FRAMES_PER_VIDEO} frames")
        for name, m in (("depth", src.depth), ("instance map", src.inst)):
            if m is not None and m.shape != src.rgb.shape[:2]:  # before any resize
                _check_registered(src, name, m.shape, size)
        try:
            check_pinhole(src.K)
        except ValueError as e:
            raise IngestError(f"{src.name}: {e}") from None
        src = resize_frame(src, size)
        if src.depth is not None:
            _count_depth_loss(src, report)
        h, w = src.rgb.shape[:2]
        if shape is None:
            shape = (h, w)
        elif (h, w) != shape:
            raise IngestError(f"{src.name}: image is {w}x{h}, earlier frames are {shape[1]}x{shape[0]}; pass `resize`")
        record = frame_record(scene, video, t, "Imported", src.K, src.cam2world, w, h, src.instances, src.source,
                              src.near_far)
        yield Frame(record, {RGB.name: src.rgb, DEPTH.name: src.depth, INST.name: src.inst})


def _check_registered(src: SourceFrame, name: str, shape: tuple[int, int], size: tuple[int, int] | None) -> None:
    """A depth or instance map of another size than its image is the image's grid at another
    resolution where its aspect is the image's to within a pixel: then `resize` brings both to
    one size (the map nearest); IngestError otherwise, or without `resize`."""
    (h, w), (H, W) = shape, src.rgb.shape[:2]
    said = f"{src.name}: {name} is {w}x{h}, image {W}x{H}"
    if abs(h - w * H / W) > 1.0:
        raise IngestError(f"{said}: it must be registered to the image (another aspect is not another resolution)")
    if size is None:
        raise IngestError(f"{said}: pass `resize` (e.g. `resize` {W}x{H}) to bring both to one size, the {name} "
                          "nearest, if it is the image's view at another resolution; else it must be registered to "
                          "the image")


def _count_depth_loss(src: SourceFrame, report: ImportReport) -> None:
    valid, lost = depth_range_loss(src.depth)
    if lost > MAX_DEPTH_LOSS * valid:
        raise IngestError(f"{src.name}: {lost} of {valid} depth values fall outside the 16-bit millimetre range "
                          "(0.5 mm to 65.535 m) once scaled to metres: is the depth unit (`depth_scale`) right?")
    if lost:
        report.depth_dropped += lost
        report.depth_dropped_frames += 1

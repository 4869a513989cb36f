"""What every importer shares: checked source frames, resizing, writing the dataset, and the
report of what an import dropped or repaired."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from nrc_data.contract.codecs import depth_range_loss
from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore
from nrc_data.geometry.camera import ORTHONORMAL, check_pinhole, orthonormalise_pose
from nrc_data.run.errors import ConfigError, DatasetError
from nrc_data.sources.collect import CollectConfig
from nrc_data.sources.driver import SceneJob, write_scenes


class IngestError(DatasetError):
    """A source frame that cannot be imported; the message names it."""


class MissingFile(IngestError):
    """A source frame lacking a file it needs: an error, or a skip with --skip-missing."""


# A frame losing more than this share of its valid depths to the 16-bit millimetre range is
# refused: a wrong depth unit loses (nearly) all of every frame's, while a right one loses at
# most the odd reading past 65.535 m, which is dropped and counted.
MAX_DEPTH_LOSS = 0.5

# Frames from outside (real captures, THOR) are stored as JPEG at this quality, above collect's
# 90: their images are re-encoded once on the way in and never again.
SOURCE_JPEG_QUALITY = 95


@dataclass
class ImportReport:
    """What an import left out or repaired, for the command to say."""

    skipped: list[str] = field(default_factory=list)
    """frames skipped (--skip-missing), each as the error that skipped it"""
    depth_dropped: int = 0
    """valid source depths the 16-bit millimetre range cannot hold, stored as 0 (no depth)"""
    depth_dropped_frames: int = 0
    """frames that lost some"""
    orthonormalised: int = 0
    """poses whose rotation was replaced by the nearest rotation"""
    largest_deviation: float = 0.0
    """the largest max |R^T R - I| of a source pose"""
    largest_deviation_frame: str = ""

    def checked_pose(self, matrix, name: str) -> np.ndarray:
        """The (4, 4) pose ``matrix`` orthonormalised, its deviation recorded; IngestError naming
        frame ``name`` unless it is a rigid transform."""
        try:
            pose, deviation = orthonormalise_pose(matrix)
        except ValueError as e:
            raise IngestError(f"{name}: pose is not a rigid transform ({e})") from None
        if deviation > ORTHONORMAL:
            self.orthonormalised += 1
        if deviation > self.largest_deviation:
            self.largest_deviation, self.largest_deviation_frame = deviation, name
        return pose

    def lines(self) -> list[str]:
        """One line per kind of thing left out or repaired (none when nothing was)."""
        out = []
        if self.skipped:
            out.append(f"skipped {len(self.skipped)} frame(s), first: {self.skipped[0]}")
        if self.depth_dropped:
            out.append(f"dropped {self.depth_dropped} depth value(s) in {self.depth_dropped_frames} frame(s): "
                       "beyond the 16-bit millimetre range (0.5 mm to 65.535 m), stored as 0 = no depth")
        if self.orthonormalised:
            out.append(f"orthonormalised {self.orthonormalised} pose(s) to the nearest rotation; largest deviation of "
                       f"R^T R from identity {self.largest_deviation:.1e} ({self.largest_deviation_frame})")
        return out


@dataclass
class SourceFrame:
    """One imported frame before writing: rgb (H, W, 3) uint8, depth (H, W) metres or None."""

    name: str  # how the source calls it, for error messages
    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray  # (3, 3)
    cam2world: np.ndarray  # (4, 4) OpenCV


@dataclass(frozen=True)
class IngestOptions:
    """How ``nrc-data ingest`` imports a source; each format reads the options it has a use for."""

    size: tuple[int, int] | None = None
    """resize images (and intrinsics) to (W, H); None: as they are"""
    skip_missing: bool = False
    """skip (and count) frames missing a file or (rgbd-folder) with an invalid pose, instead of refusing"""
    intrinsics: Path | None = None
    """rgbd-folder: a 3x3 (or ScanNet's 4x4) intrinsics file"""
    fx: float | None = None
    """rgbd-folder, without an intrinsics file: focal lengths and principal point, in pixels"""
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    videos_per_scene: int = CollectConfig.videos_per_scene
    """ai2thor: videos per scene (as collect's)"""
    actions: int = CollectConfig.actions
    """ai2thor: actions (= frames) per video"""
    resolution: int = CollectConfig.resolution
    """ai2thor: image width and height"""
    fov: float = CollectConfig.fov
    """ai2thor: vertical field of view, degrees"""
    seed: int = CollectConfig.seed
    """ai2thor: the planner's seed"""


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


def resize_frame(frame: SourceFrame, size: tuple[int, int] | None) -> SourceFrame:
    """Scale image and intrinsics together: pixel edges stay put, so fx and cx scale by W'/W
    and fy and cy by H'/H (the contract's pixel-centre convention). Depth: nearest neighbour."""
    if size is None:
        return frame
    h, w = frame.rgb.shape[:2]
    W, H = size
    sx, sy = W / w, H / h
    K = frame.K.copy()
    K[0, 0], K[0, 2], K[1, 1], K[1, 2] = K[0, 0] * sx, K[0, 2] * sx, K[1, 1] * sy, K[1, 2] * sy
    rgb = cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
    # INTER_NEAREST_EXACT samples at pixel centres (plain INTER_NEAREST is shifted by up to
    # (scale - 1) / 2 pixels); depths are never blended.
    depth = None if frame.depth is None else cv2.resize(frame.depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
    return SourceFrame(frame.name, rgb, depth, K, frame.cam2world)


def read_image(path: Path, name: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB; an RGBA image (NeRF-synthetic) is composited onto white, as NeRF
    tools do."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim not in (2, 3):
        raise IngestError(f"{name}: {path} is not a readable image")
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        alpha = img[..., 3:4].astype(np.float32) / 255.0
        img = (img[..., :3] * alpha + 255.0 * (1 - alpha) + 0.5).astype(np.uint8)
    return img[..., 2::-1].copy()


def read_depth_png(path: Path, name: str, metres_per_unit: float) -> np.ndarray:
    """(H, W) float32 metres of a depth image. A scale too large for float32 gives inf (and
    0 * inf NaN, no depth) without numpy's warnings: the range check counts those as lost."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise IngestError(f"{name}: {path} is not a single-channel depth image")
    with np.errstate(over="ignore", invalid="ignore"):
        return img.astype(np.float32) * np.float32(metres_per_unit)


def to_frames(sources: Iterable[SourceFrame], size: tuple[int, int] | None, report: ImportReport) -> Iterator[Frame]:
    """Contract frames (scene 0, video 0, t in order), all of one image size; depth the 16-bit
    range cannot hold is counted in ``report`` (IngestError past MAX_DEPTH_LOSS of a frame)."""
    shape = None
    for t, src in enumerate(sources):
        if src.depth is not None and src.depth.shape != src.rgb.shape[:2]:  # before any resize
            raise IngestError(f"{src.name}: depth is {src.depth.shape[1]}x{src.depth.shape[0]}, image "
                              f"{src.rgb.shape[1]}x{src.rgb.shape[0]}: depth must be registered to the image")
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
        yield Frame(src.rgb, src.depth, None, frame_record(0, 0, t, "Imported", src.K, src.cam2world, w, h))


def _count_depth_loss(src: SourceFrame, report: ImportReport) -> None:
    valid, lost = depth_range_loss(src.depth)
    if lost > MAX_DEPTH_LOSS * valid:
        raise IngestError(f"{src.name}: {lost} of {valid} depth values fall outside the 16-bit millimetre range "
                          "(0.5 mm to 65.535 m) once scaled to metres: is the depth unit right?")
    if lost:
        report.depth_dropped += lost
        report.depth_dropped_frames += 1


def write_dataset(out: Path, generator: dict, sources: Iterable[SourceFrame], size, report: ImportReport,
                  jpeg_quality: int = SOURCE_JPEG_QUALITY) -> dict:
    """Write the imported frames as a frame dataset with one shard (``out`` locked meanwhile);
    return its manifest. What was dropped goes into ``report``."""
    def import_scene(root: str, scene: int) -> dict:
        store = FrameStore(Path(root))
        entry = store.write_shard(scene, to_frames(sources, size, report), jpeg_quality)
        if entry["samples"] == 0:
            store.shard_path(scene).unlink()
            raise IngestError(f"{out}: no frame was imported (all skipped?); nothing written")
        return entry

    return write_scenes(out, "nrc-data ingest", generator, import_scene, [SceneJob(0, (0,))], {})

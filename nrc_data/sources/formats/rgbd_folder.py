"""Posed RGB-D video folders in the 7-Scenes / ScanNet-export style: ``frame-000000.color.jpg|png``,
``frame-000000.depth.png`` (16-bit, millimetres by default, 0 = none), ``frame-000000.pose.txt``
(4x4 camera-to-world, OpenCV); intrinsics for every frame (``intrinsics`` FILE or ``fx fy cx
cy``) or per frame (``frame-000000.intrinsics.txt``); labels optional: ``frame-000000.inst.png``
(16-bit instance ids, 0 = none) named by the scene's ``classes.json`` ({"<id>": "<class name>"}).

A capture is a folder of such frames: one video, its frames in index order. What one frame
has (depth, labels, its own intrinsics) every frame of the video must have.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nrc_data.geometry.camera import check_pinhole
from nrc_data.run.fileio import read_json
from nrc_data.sources.imports import IngestError, IngestOptions

from .checks import checked_pose, image_size, pinhole
from .views import CameraView, VideoListing

CAPTURE = "a folder of frame-NNNNNN.color.jpg|png files"
OPTIONS = ("intrinsics", "fx", "fy", "cx", "cy")
DEPTH_UNIT = 1e-3  # metres per depth unit unless `depth_scale` says otherwise: millimetres
KINDS = ("color", "depth", "pose", "intrinsics", "inst")
_FILE = re.compile(r"^(frame-(\d+))\.(color\.(?:jpg|jpeg|png)|depth\.png|pose\.txt|intrinsics\.txt|inst\.png)$")
_COLOUR = re.compile(r"^frame-\d+\.color\.(?:jpg|jpeg|png)$")


def videos_of(path: Path) -> list[Path] | None:
    if path.is_dir() and any(_COLOUR.match(p.name) for p in path.iterdir()):
        return [path]
    return None


def read_intrinsics(path: Path) -> np.ndarray:
    """(3, 3) K from a 3x3 matrix as whitespace-separated text, or a 4x4 one (ScanNet's) that
    pads it with the identity; IngestError naming the file unless it is pinhole intrinsics
    (no skew, last row 0 0 1), the only ones the index's fx fy cx cy can hold."""
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise IngestError(f"{path}: not a readable intrinsics file ({e})") from None
    if m.shape not in ((3, 3), (4, 4)):
        raise IngestError(f"{path}: intrinsics must be a 3x3 (or 4x4) matrix, got shape {m.shape}")
    if m.shape == (4, 4) and not (np.allclose(m[:3, 3], 0) and np.allclose(m[3], [0, 0, 0, 1])):
        raise IngestError(f"{path}: a 4x4 intrinsics matrix must pad its 3x3 one with the identity "
                          f"(last column 0 0 0 1 and last row 0 0 0 1), got {m.tolist()}")
    try:
        return check_pinhole(m[:3, :3])
    except ValueError as e:
        raise IngestError(f"{path}: {e}") from None


@dataclass
class FrameFiles:
    """The files of one frame of a folder, None where missing."""

    stem: str  # frame-000000
    color: Path | None = None
    depth: Path | None = None
    pose: Path | None = None
    intrinsics: Path | None = None
    inst: Path | None = None


def list_frames(src: Path) -> list[FrameFiles]:
    """Every frame any file names, in index order."""
    src = Path(src)
    if not src.is_dir():
        raise IngestError(f"{src}: no such folder")
    frames: dict[int, FrameFiles] = {}
    for path in src.iterdir():
        if m := _FILE.match(path.name):
            files = frames.setdefault(int(m.group(2)), FrameFiles(m.group(1)))
            kind = m.group(3).split(".")[0]
            if getattr(files, kind) is not None:
                raise IngestError(f"{path}: frame {files.stem} has two {kind} files ({getattr(files, kind).name})")
            setattr(files, kind, path)
    if not any(f.color for f in frames.values()):
        raise IngestError(f"{src}: no frame-NNNNNN.color.jpg|png files")
    return [frames[i] for i in sorted(frames)]


def shared_intrinsics(options: IngestOptions) -> np.ndarray | None:
    """(3, 3) K every frame shares, from the options: their intrinsics file, or fx fy cx cy;
    None where they give none."""
    given = [options.fx, options.fy, options.cx, options.cy]
    if options.intrinsics is not None:
        if any(v is not None for v in given):  # one would be ignored, and the manifest would record both
            raise IngestError("rgbd-folder takes `intrinsics` FILE or `fx` `fy` `cx` `cy`, not both")
        return read_intrinsics(options.intrinsics)
    if all(v is None for v in given):
        return None
    if None in given:
        raise IngestError("rgbd-folder needs all of `fx` `fy` `cx` `cy` (or `intrinsics` FILE)")
    return np.array([[options.fx, 0.0, options.cx], [0.0, options.fy, options.cy], [0.0, 0.0, 1.0]])


def read_classes(scene: Path) -> dict[int, str]:
    """A scene's ``classes.json``: instance id -> class name."""
    path = scene / "classes.json"
    try:
        doc = read_json(path)
    except FileNotFoundError:
        raise IngestError(f"{path}: missing (the scene's frames have inst.png labels; classes.json names their "
                          "instance ids' classes)") from None
    except ValueError as e:  # naming the file already
        raise IngestError(str(e)) from None
    except OSError as e:
        raise IngestError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(doc, dict) or not all(isinstance(k, str) and k.isdigit() and 0 < int(k) <= 65535
                                            and isinstance(v, str) and v for k, v in doc.items()):
        raise IngestError(f"{path}: must map instance ids 1..65535 (as strings) to class names, "
                          'like {"1": "Chair", "2": "Table"}')
    return {int(k): v for k, v in doc.items()}


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    """The views of one folder; a frame missing a file goes to ``missing``, one with an invalid
    pose to ``lost`` where ``skip_missing`` (ScanNet's -inf poses of lost tracking), else refused."""
    frames = list_frames(path)
    shared = shared_intrinsics(options)
    has = {kind: any(getattr(f, kind) for f in frames) for kind in ("depth", "intrinsics", "inst")}
    if shared is not None and has["intrinsics"]:
        raise IngestError(f"{path}: its frames have their own intrinsics files; leave out `intrinsics` "
                          "(and `fx` `fy` `cx` `cy`)")
    if shared is None and not has["intrinsics"]:
        raise IngestError("rgbd-folder needs `intrinsics` FILE or all of `fx` `fy` `cx` `cy` (or frame-*.intrinsics.txt)")
    listing = VideoListing([], classes=read_classes(scene) if has["inst"] else None)
    for files in frames:
        where = f"{path} {files.stem}"
        lacking = [kind for kind in KINDS if getattr(files, kind) is None and (kind in ("color", "pose") or has.get(kind))]
        if lacking:
            suffix = {"color": "color.jpg|png", "depth": "depth.png", "pose": "pose.txt",
                      "intrinsics": "intrinsics.txt", "inst": "inst.png"}[lacking[0]]
            listing.missing.append(f"{where}: {files.stem}.{suffix} missing")
            continue
        try:
            pose, deviation = checked_pose(_load_pose(files.pose, where), where)
        except IngestError as e:
            if not options.skip_missing:
                raise
            listing.lost.append(str(e))
            continue
        size = image_size(files.color)
        K = shared if shared is not None else read_intrinsics(files.intrinsics)
        K = pinhole(K[0, 0], K[1, 1], K[0, 2], K[1, 2], where, size)
        listing.views.append(CameraView(files.color.name, where, files.color, K, pose, *size, deviation,
                                        depth=files.depth, depth_scale=options.depth_scale or DEPTH_UNIT,
                                        labels=files.inst))
    return listing


def _load_pose(path: Path, where: str) -> np.ndarray:
    try:
        return np.loadtxt(path, dtype=np.float64)
    except ValueError as e:
        raise IngestError(f"{where}: {path.name} is not a 4x4 matrix ({e})") from None

"""Posed RGB-D video folders in the 7-Scenes / ScanNet-export style: frame-000000.color.jpg|png,
frame-000000.depth.png (16-bit millimetres, 0 = none), frame-000000.pose.txt (4x4
camera-to-world, OpenCV), one intrinsics matrix for the sequence."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from nrc_data.geometry.camera import check_pinhole
from nrc_data.sources.imports import (
    ImportReport,
    IngestError,
    IngestOptions,
    MissingFile,
    SourceFrame,
    read_depth_png,
    read_image,
    write_dataset,
)

_FILE = re.compile(r"^(frame-(\d+))\.(color\.(?:jpg|jpeg|png)|depth\.png|pose\.txt)$")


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


def list_frames(src: Path) -> list[FrameFiles]:
    """Every frame any file names (colour image, depth or pose), in index order."""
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


def _pose(files: FrameFiles, name: str, report: ImportReport) -> np.ndarray:
    try:
        matrix = np.loadtxt(files.pose, dtype=np.float64)
    except ValueError as e:
        raise IngestError(f"{name}: {files.pose.name} is not a 4x4 matrix ({e})") from None
    return report.checked_pose(matrix, name)  # ScanNet marks lost tracking with -inf poses


def read_frames(src: Path, K: np.ndarray, skip_invalid: bool, report: ImportReport) -> Iterator[SourceFrame]:
    frames = list_frames(src)
    with_depth = any(f.depth for f in frames)  # then every frame needs one: depth is all or none
    for files in frames:
        name = f"{src} {files.stem}"
        try:
            if files.color is None:
                raise MissingFile(f"{name}: {files.stem}.color.jpg|png missing (its other files are there)")
            if files.pose is None:
                raise MissingFile(f"{name}: {files.stem}.pose.txt missing")
            if with_depth and files.depth is None:
                raise MissingFile(f"{name}: {files.stem}.depth.png missing (other frames have depth)")
            pose = _pose(files, name, report)
        except IngestError as e:
            if not skip_invalid:
                raise
            report.skipped.append(str(e))
            continue
        depth = read_depth_png(files.depth, name, 1e-3) if files.depth else None
        yield SourceFrame(name, read_image(files.color, name), depth, K.copy(), pose)


def intrinsics_of(options: IngestOptions) -> np.ndarray:
    """(3, 3) K from the options: their intrinsics file, or fx fy cx cy."""
    if options.intrinsics is not None:
        return read_intrinsics(options.intrinsics)
    if None in (options.fx, options.fy, options.cx, options.cy):
        raise ValueError("rgbd-folder needs `intrinsics` FILE or all of `fx` `fy` `cx` `cy`")
    return np.array([[options.fx, 0.0, options.cx], [0.0, options.fy, options.cy], [0.0, 0.0, 1.0]])


def ingest(src: Path, out: Path, options: IngestOptions) -> tuple[dict, ImportReport]:
    """Import a folder; return the manifest and what was skipped (a missing file, an invalid
    pose: with ``skip_missing``), dropped or repaired."""
    K, size, skip_invalid = intrinsics_of(options), options.size, options.skip_missing
    generator = {"backend": "rgbd-folder", "seed": 0, "source": str(src), "frames": len(list_frames(src)),
                 "K": K.tolist(), "resize": list(size) if size else None, "skip_invalid": skip_invalid}
    report = ImportReport()
    return write_dataset(out, generator, read_frames(src, K, skip_invalid, report), size, report), report

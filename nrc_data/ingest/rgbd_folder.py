"""Posed RGB-D video folders in the 7-Scenes / ScanNet-export style: frame-000000.color.jpg|png,
frame-000000.depth.png (16-bit millimetres, 0 = none), frame-000000.pose.txt (4x4
camera-to-world, OpenCV), one intrinsics matrix for the sequence."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import numpy as np

from .common import IngestError, SourceFrame, checked_pose, read_depth_png, read_image, write_dataset

_COLOR = re.compile(r"^frame-(\d+)\.color\.(jpg|jpeg|png)$")


def read_intrinsics(path: Path) -> np.ndarray:
    """A 3x3 matrix as whitespace-separated text (a 4x4 one is cut to its 3x3 corner)."""
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise IngestError(f"{path}: not a readable intrinsics file ({e})") from None
    if m.shape not in ((3, 3), (4, 4)) or m[0, 0] <= 0 or m[1, 1] <= 0:
        raise IngestError(f"{path}: intrinsics must be a 3x3 (or 4x4) matrix with positive focal lengths, got shape {m.shape}")
    return m[:3, :3]


def list_frames(src: Path) -> list[tuple[int, Path]]:
    src = Path(src)
    if not src.is_dir():
        raise IngestError(f"{src}: no such folder")
    frames = sorted((int(m.group(1)), src / name) for name in (p.name for p in src.iterdir()) if (m := _COLOR.match(name)))
    if not frames:
        raise IngestError(f"{src}: no frame-NNNNNN.color.jpg|png files")
    return frames


def read_frames(src: Path, K: np.ndarray, skip_invalid: bool, skipped: list[str]) -> Iterator[SourceFrame]:
    for index, color in list_frames(src):
        stem = color.name.split(".")[0]
        name = f"{src} {stem}"
        pose_path, depth_path = color.with_name(f"{stem}.pose.txt"), color.with_name(f"{stem}.depth.png")
        try:
            if not pose_path.is_file():
                raise IngestError(f"{name}: {pose_path.name} missing")
            try:
                pose = np.loadtxt(pose_path, dtype=np.float64)
            except ValueError as e:
                raise IngestError(f"{name}: {pose_path.name} is not a 4x4 matrix ({e})") from None
            pose = checked_pose(pose, name)  # ScanNet marks lost tracking with -inf poses
        except IngestError:
            if not skip_invalid:
                raise
            skipped.append(stem)
            continue
        depth = read_depth_png(depth_path, name, 1e-3) if depth_path.is_file() else None
        yield SourceFrame(name, read_image(color, name), depth, K.copy(), pose)


def ingest(src: Path, out: Path, K: np.ndarray, size=None, skip_invalid: bool = False) -> tuple[dict, list[str]]:
    """Import a folder; return the manifest and the frames skipped for a missing or invalid pose."""
    generator = {"backend": "rgbd-folder", "seed": 0, "source": str(src), "frames": len(list_frames(src)),
                 "K": K.tolist(), "resize": list(size) if size else None, "skip_invalid": skip_invalid}
    skipped: list[str] = []
    return write_dataset(out, generator, read_frames(src, K, skip_invalid, skipped), size), skipped

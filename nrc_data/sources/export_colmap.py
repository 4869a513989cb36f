"""``nrc-data export --format colmap``: one scene, all its videos, out to a COLMAP model, for
tools that read nothing else (gsplat).

DIR/images/<key>.<ext>           the frames' images as stored (their keys are unique in a scene)
DIR/depth/<key>.png              their depth where they have it (16-bit millimetres, as stored)
DIR/sparse/0/cameras.{txt,bin}   one PINHOLE camera (fx fy cx cy) per distinct K and size
DIR/sparse/0/images.{txt,bin}    per frame, in video and time order: the world-to-camera pose
DIR/sparse/0/points3D.{txt,bin}  points back-projected from the depth, else none
DIR/.nrc-export                  the marker of an export (``export``)

The model is COLMAP's "Output Format" (doc/format.rst), text and binary side by side (COLMAP
reads the binary where both are), without rigs or frames, which every COLMAP reads (3.12 on
makes one-camera rigs of such a model). Conventions: COLMAP's camera axes and pixels are the
contract's (x right, y down, z forward; the top-left pixel's centre at (0.5, 0.5)), so K is
written as it is, and an image's pose is ``X_c = R X_w + t`` with R, t those of the inverse of
its cam2world, R as a unit quaternion (qw, qx, qy, qz), qw >= 0. The world stays the dataset's.

COLMAP's model holds no depth; its points3D are what the frames' depth says instead: each
frame's depth on a grid of every ``stride``-th pixel (the stride that keeps the scene to about
MAX_POINTS points), each point back-projected through its pixel's centre, coloured by its
image, and observed by that frame alone (a track of one: the image's POINTS2D entry at the
pixel's centre, its reprojection error 0). Frames without depth add none.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nrc_data.contract.fields import DEPTH, RGB
from nrc_data.contract.manifest import load_index, load_manifest, refuse_unposed
from nrc_data.contract.reader import FrameReader
from nrc_data.geometry.camera import backproject_depth
from nrc_data.run.claim import replace_marked_output
from nrc_data.run.fileio import write_bytes_atomic
from nrc_data.run.lock import output_lock
from nrc_data.sources.export import MARKER, frame_files, pick_scene, pick_video
from nrc_data.sources.formats.colmap_poses import quaternion

MODEL = "sparse/0"
MODEL_FILES = [f"{MODEL}/{name}.{ext}" for ext in ("txt", "bin") for name in ("cameras", "images", "points3D")]
LAST = MODEL_FILES[-1]  # points3D.bin, written last: its presence means the export is complete
MAX_POINTS = 100_000  # of points3D a scene's depth gives, about (gsplat starts from the points)
PINHOLE = 1  # COLMAP's model id (src/colmap/sensor/models/base.h)


@dataclass
class FramePoints:
    """The points3D one frame's depth gives, observed by its image alone: ``xy`` (N, 2) where,
    in COLMAP's pixels (the pixels' centres), ``xyz`` (N, 3) world points, ``rgb`` (N, 3) uint8
    their colours; their ids ``first_id`` ... ``first_id + N - 1``, each the image's POINTS2D
    entry of the same index."""

    xy: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    first_id: int

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.first_id, self.first_id + len(self.xy))


@dataclass
class ExportImage:
    """An images.* entry: world-to-camera quaternion and translation, and its points."""

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    points: FramePoints | None = None


@dataclass
class ExportModel:
    """What the model's files hold: the cameras by their values, the images in order, how many
    points their depth gave."""

    cameras: dict[tuple, int] = field(default_factory=dict)  # (width, height, fx, fy, cx, cy) -> camera id
    images: list[ExportImage] = field(default_factory=list)
    num_points: int = 0


def export_colmap(data: Path, out: Path, scene: int | None = None, video: int | None = None) -> Path:
    """Write scene ``scene`` of the frame dataset ``data`` (left out where it holds one) with all
    its videos, or its ``video`` alone, as a COLMAP project in ``out``; return the model's folder."""
    data, out = Path(data), Path(out)
    manifest = load_manifest(data, kind="frames")
    refuse_unposed(data, manifest, "an export writes each frame's camera pose")
    rows = load_index(data, manifest).to_pylist()
    if video is None:
        scene = pick_scene(data, sorted({r["scene"] for r in rows}), scene)
    else:
        scene, video = pick_video(data, sorted({(r["scene"], r["video"]) for r in rows}), scene, video)
    rows = sorted((r for r in rows if r["scene"] == scene and video in (None, r["video"])),
                  key=lambda r: (r["video"], r["t"]))
    files = [f for row in rows for f in frame_files(row).values()] + MODEL_FILES
    with output_lock(out, "nrc-data export"):
        replace_marked_output(out, MARKER, "an export", files, LAST,
                              {"source": str(data), "scene": scene, "video": video, "format": "colmap"})
        model = _write_frames(data, out, rows)
        write_text_model(out / MODEL, model)
        write_binary_model(out / MODEL, model)  # points3D.bin, LAST, at the very end
    return out / MODEL


def _write_frames(data: Path, out: Path, rows: list[dict]) -> ExportModel:
    """Write each frame's image (and depth) and gather the model's cameras, images and points."""
    model, stride = ExportModel(), _stride(rows)
    with FrameReader(data) as reader:
        for image_id, row in enumerate(rows, start=1):
            files = frame_files(row)
            image_file, depth_file = files[RGB.name], files.get(DEPTH.name)
            frame = reader.frame(row, fields=(RGB.name, DEPTH.name) if depth_file else ())
            record = frame.record
            write_bytes_atomic(out / image_file, reader.read(row, "rgb"))
            if depth_file:
                write_bytes_atomic(out / depth_file, reader.read(row, "depth"))
            K, cam2world = np.array(record["K"]), np.array(record["cam2world"])
            key = (record["width"], record["height"], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            camera_id = model.cameras.setdefault(key, len(model.cameras) + 1)
            R = cam2world[:3, :3].T  # world-to-camera: the inverse of cam2world
            image = ExportImage(image_id, quaternion(R), -R @ cam2world[:3, 3], camera_id, Path(image_file).name)
            if depth_file:
                image.points = _frame_points(frame.rgb, frame.depth, K, cam2world, stride, model.num_points + 1)
                model.num_points += len(image.points.xy)
            model.images.append(image)
    return model


def _stride(rows: list[dict]) -> int:
    """Every how many pixels (in x and y) depth gives a point: about MAX_POINTS in all (the
    frames' index rows)."""
    pixels = sum(r["width"] * r["height"] for r in rows if r["depth_offset"] is not None)
    return max(1, math.ceil(math.sqrt(pixels / MAX_POINTS)))


def _frame_points(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, cam2world: np.ndarray, stride: int,
                  first_id: int) -> FramePoints:
    """The points of one frame's depth (H, W) with valid depth on the grid of ``stride``."""
    first = stride // 2  # the grid backproject_depth takes: pixels first, first + stride, ...
    valid = depth[first::stride, first::stride] > 0
    rows, cols = np.nonzero(valid)
    xy = np.column_stack([first + cols * stride + 0.5, first + rows * stride + 0.5])
    world = backproject_depth(depth, K, cam2world, stride)[valid]
    return FramePoints(xy, world, rgb[first::stride, first::stride][valid], first_id)


# --- the model's files ----------------------------------------------------------------------

def write_text_model(folder: Path, model: ExportModel) -> None:
    """cameras.txt, images.txt, points3D.txt as COLMAP writes them (floats in full: repr)."""
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(model.cameras)}"]
    lines += [f"{camera_id} PINHOLE {w} {h} {_floats((fx, fy, cx, cy))}"
              for (w, h, fx, fy, cx, cy), camera_id in model.cameras.items()]
    write_bytes_atomic(folder / "cameras.txt", ("\n".join(lines) + "\n").encode())
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(model.images)}"]
    points = ["# 3D point list with one line of data per point:",
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
              f"# Number of points: {model.num_points}"]
    for im in model.images:
        lines.append(f"{im.image_id} {_floats(im.qvec)} {_floats(im.tvec)} {im.camera_id} {im.name}")
        p = im.points
        if p is None:
            lines.append("")
            continue
        lines.append(" ".join(f"{x!r} {y!r} {i}" for (x, y), i in zip(p.xy.tolist(), p.ids.tolist())))
        points += [f"{i} {x!r} {y!r} {z!r} {r} {g} {b} 0.0 {im.image_id} {index}"
                   for index, (i, (x, y, z), (r, g, b)) in enumerate(zip(p.ids.tolist(), p.xyz.tolist(),
                                                                         p.rgb.tolist()))]
    write_bytes_atomic(folder / "images.txt", ("\n".join(lines) + "\n").encode())
    write_bytes_atomic(folder / "points3D.txt", ("\n".join(points) + "\n").encode())


def _floats(values) -> str:
    return " ".join(repr(float(v)) for v in values)


# points2D and points3D entries of the binary files, packed (numpy's unaligned structured dtypes)
POINT2D = np.dtype([("xy", "<f8", 2), ("point3D_id", "<i8")])
POINT3D = np.dtype([("point3D_id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"),
                    ("track_length", "<u8"), ("image_id", "<u4"), ("point2D_idx", "<u4")])


def write_binary_model(folder: Path, model: ExportModel) -> None:
    """cameras.bin, images.bin, points3D.bin (src/colmap/scene/reconstruction_io_binary.cc: little
    endian; uint32 camera and image ids, uint64 point ids and counts; points3D.bin last)."""
    out = [struct.pack("<Q", len(model.cameras))]
    for (w, h, fx, fy, cx, cy), camera_id in model.cameras.items():
        out.append(struct.pack("<IiQQ4d", camera_id, PINHOLE, w, h, fx, fy, cx, cy))
    write_bytes_atomic(folder / "cameras.bin", b"".join(out))
    images, points = [struct.pack("<Q", len(model.images))], [struct.pack("<Q", model.num_points)]
    for im in model.images:
        images.append(struct.pack("<I4d3dI", im.image_id, *im.qvec, *im.tvec, im.camera_id))
        images.append(im.name.encode("utf-8") + b"\0")
        p = im.points
        images.append(struct.pack("<Q", 0 if p is None else len(p.xy)))
        if p is None:
            continue
        observed = np.zeros(len(p.xy), POINT2D)
        observed["xy"], observed["point3D_id"] = p.xy, p.ids
        entries = np.zeros(len(p.xy), POINT3D)
        entries["point3D_id"], entries["xyz"], entries["rgb"] = p.ids, p.xyz, p.rgb
        entries["track_length"], entries["image_id"], entries["point2D_idx"] = 1, im.image_id, np.arange(len(p.xy))
        images.append(observed.tobytes())
        points.append(entries.tobytes())
    write_bytes_atomic(folder / "images.bin", b"".join(images))
    write_bytes_atomic(folder / "points3D.bin", b"".join(points))

"""``nrc-data export --format transforms-json``: frames out to a nerfstudio transforms.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..camera import GL_TO_CV
from ..fileio import write_bytes_atomic, write_json_atomic
from ..frames import DatasetError, FrameReader, load_index, load_manifest
from ..lock import output_lock


def export_transforms_json(data: Path, out: Path, scene: int | None = None, video: int | None = None) -> Path:
    """Write one video as DIR/images/<key>.<ext>, DIR/depth/<key>.png (16-bit mm) and
    DIR/transforms.json with OpenGL camera-to-world matrices and per-frame intrinsics."""
    data, out = Path(data), Path(out)
    manifest = load_manifest(data, kind="frames")
    rows = load_index(data, manifest).to_pylist()
    videos = sorted({(r["scene"], r["video"]) for r in rows})
    if scene is None and video is None and len(videos) == 1:
        scene, video = videos[0]
    if (scene, video) not in videos:
        raise DatasetError(f"{data}: holds {len(videos)} videos; pick one with --scene and --video "
                           f"(for example --scene {videos[0][0]} --video {videos[0][1]})")
    rows = [r for r in rows if (r["scene"], r["video"]) == (scene, video)]
    with output_lock(out, "nrc-data export"):
        return _write_export(data, out, rows)


def _write_export(data: Path, out: Path, rows: list[dict]) -> Path:
    frames = []
    with FrameReader(data) as reader:
        for row in rows:
            record = json.loads(reader.read(row, "json"))
            ext = row["rgb_name"].split(".", 1)[1]
            image = f"images/{row['key']}.{ext}"
            write_bytes_atomic(out / image, reader.read(row, "rgb"))
            K = record["K"]
            # GL_TO_CV is its own inverse: cam2world_gl = cam2world_cv @ GL_TO_CV.
            entry = {"file_path": image, "transform_matrix": (np.array(record["cam2world"]) @ GL_TO_CV).tolist(),
                     "fl_x": K[0][0], "fl_y": K[1][1], "cx": K[0][2], "cy": K[1][2], "w": record["width"], "h": record["height"]}
            if row["depth_offset"] is not None:
                entry["depth_file_path"] = f"depth/{row['key']}.png"
                write_bytes_atomic(out / entry["depth_file_path"], reader.read(row, "depth"))
            frames.append(entry)
    doc = {"camera_model": "OPENCV", "depth_unit_scale_factor": 1e-3, "frames": frames}
    write_json_atomic(out / "transforms.json", doc)
    return out / "transforms.json"

"""``nrc-data export --format transforms-json``: frames out to a nerfstudio transforms.json.

An export is written whole: into an empty folder, or over an older export (marked by
``.nrc-export``, which lists its files), whose files go first so that none of its images
survive; a folder holding anything else is refused, never emptied.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nrc_data.contract.fields import DEPTH, FIELDS, RGB
from nrc_data.contract.manifest import load_index, load_manifest, refuse_unposed, scene_ranges
from nrc_data.contract.reader import FrameReader
from nrc_data.geometry.camera import GL_TO_CV
from nrc_data.run.claim import replace_marked_output
from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import write_bytes_atomic, write_json_atomic
from nrc_data.run.lock import output_lock

MARKER = ".nrc-export"  # written first, listing its files: an export, finished or interrupted, that may be replaced
LAST = "transforms.json"  # written last: its presence means the export is complete
# The fields an export writes, each into its folder, under the transforms.json key nerfstudio
# reads it by (it reads no other per-pixel field); in the order of the frames' entries.
EXPORTED = {RGB.name: ("images", "file_path"), DEPTH.name: ("depth", "depth_file_path")}


def export_transforms_json(data: Path, out: Path, scene: int | None = None, video: int | None = None) -> Path:
    """Write one video as DIR/images/<key>.<ext>, DIR/depth/<key>.png (16-bit mm) and
    DIR/transforms.json with OpenGL camera-to-world matrices and per-frame intrinsics."""
    data, out = Path(data), Path(out)
    manifest = load_manifest(data, kind="frames")
    refuse_unposed(data, manifest, "an export writes each frame's camera pose")
    rows = load_index(data, manifest).to_pylist()
    scene, video = pick_video(data, sorted({(r["scene"], r["video"]) for r in rows}), scene, video)
    rows = [r for r in rows if (r["scene"], r["video"]) == (scene, video)]
    files = [f for row in rows for f in frame_files(row).values()] + [LAST]
    with output_lock(out, "nrc-data export"):
        replace_marked_output(out, MARKER, "an export", files, LAST, {"source": str(data), "scene": scene, "video": video})
        return _write_export(data, out, rows)


def export_as(fmt: str, data: Path, out: Path, scene: int | None = None, video: int | None = None) -> Path:
    """``nrc-data export --format fmt``: "transforms-json" (one video), "colmap" (one scene, all
    its videos or ``video`` alone: ``export_colmap``)."""
    if fmt == "transforms-json":
        return export_transforms_json(data, out, scene, video)
    from nrc_data.sources.export_colmap import export_colmap  # it builds on this module

    return export_colmap(data, out, scene, video)


def pick_scene(data: Path, scenes: list[int], scene: int | None) -> int:
    """The scene asked for among ``scenes`` (sorted), or the only one; DatasetError saying what
    exists otherwise."""
    if scene is None and len(scenes) == 1:
        return scenes[0]
    if scene is None:
        raise DatasetError(f"{data}: pick a scene with `scene` (it holds scenes {scene_ranges(scenes)})")
    if scene not in scenes:
        raise DatasetError(f"{data}: no scene {scene}; it holds scenes {scene_ranges(scenes)}")
    return scene


def pick_video(data: Path, videos: list[tuple[int, int]], scene: int | None, video: int | None) -> tuple[int, int]:
    """The (scene, video) asked for among ``videos`` (sorted), either left out where only one
    fits; DatasetError saying what exists otherwise."""
    scenes = sorted({s for s, _ in videos})
    if scene is None and video is None and len(scenes) > 1:
        raise DatasetError(f"{data}: holds {len(videos)} videos; pick one with `scene` and `video` "
                           f"(for example `scene` {videos[0][0]} `video` {videos[0][1]})")
    scene = pick_scene(data, scenes, scene)
    of_scene = [v for s, v in videos if s == scene]
    if video is None and len(of_scene) > 1:
        raise DatasetError(f"{data}: scene {scene} has videos {of_scene}: pick one with `video`")
    if video is not None and video not in of_scene:
        raise DatasetError(f"{data}: scene {scene} has no video {video}; its videos are {of_scene}")
    return scene, of_scene[0] if video is None else video


def frame_files(row: dict) -> dict[str, str]:
    """The files of a frame (its index row) in an export: field name -> path, of each field of
    EXPORTED that the frame has (the image's extension the frame's own)."""
    files = {}
    for name, (folder, _) in EXPORTED.items():
        if row.get(f"{name}_offset") is not None:
            ext = row["rgb_name"].split(".", 1)[1] if name == RGB.name else FIELDS[name].extensions[0]
            files[name] = f"{folder}/{row['key']}.{ext}"
    return files


def _write_export(data: Path, out: Path, rows: list[dict]) -> Path:
    frames = []
    with FrameReader(data) as reader:
        for row in rows:
            record = reader.record(row)
            files = frame_files(row)
            for name, path in files.items():
                write_bytes_atomic(out / path, reader.read(row, name))
            K = record["K"]
            # GL_TO_CV is its own inverse: cam2world_gl = cam2world_cv @ GL_TO_CV.
            entry = {"file_path": files.pop(RGB.name),
                     "transform_matrix": (np.array(record["cam2world"]) @ GL_TO_CV).tolist(),
                     "fl_x": K[0][0], "fl_y": K[1][1], "cx": K[0][2], "cy": K[1][2], "w": record["width"], "h": record["height"]}
            frames.append({**entry, **{EXPORTED[name][1]: path for name, path in files.items()}})
    doc = {"camera_model": "OPENCV", "depth_unit_scale_factor": 1e-3, "frames": frames}
    write_json_atomic(out / LAST, doc)
    return out / LAST

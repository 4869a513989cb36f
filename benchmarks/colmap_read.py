"""Reading a COLMAP model: the importer's own reader against pycolmap's (COLMAP's C++ reader),
one JSON line.

The model: synthesised and written by pycolmap (``synthesize_dataset``: one camera, FRAMES
images, POINTS points each image sees), text and binary. In the same run, best of ROUNDS each:
- ours_s: ``read_model`` and ``world_to_camera`` (cameras, images with their poses; the
  POINTS2D skipped, points3D not read), what the import reads;
- pycolmap_s: ``pycolmap.Reconstruction(folder)``, which reads every file, points3D and the
  observations included, and has no way to read less;
- ratio: pycolmap_s / ours_s (above 1: ours is faster), per format; max_pose_error: the largest
  difference of an image's world-to-camera matrix between the two readers.

    python benchmarks/colmap_read.py [--frames 300 --points 3000 --rounds 3]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from nrc_data.sources.formats.colmap_model import read_model
from nrc_data.sources.formats.colmap_poses import world_to_camera


def synthetic_model(folder: Path, frames: int, points: int) -> pycolmap.Reconstruction:
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, frames
    options.num_points3D = points
    pycolmap.set_random_seed(0)
    reconstruction = pycolmap.synthesize_dataset(options)
    for fmt in ("text", "binary"):
        (folder / fmt).mkdir(parents=True)
        getattr(reconstruction, f"write_{fmt}")(str(folder / fmt))
    return reconstruction


def best_of(rounds: int, read) -> tuple[float, object]:
    times, result = [], None
    for _ in range(rounds):
        start = time.perf_counter()
        result = read()
        times.append(time.perf_counter() - start)
    return min(times), result


def ours(folder: Path, binary: bool) -> dict[int, np.ndarray]:
    poses, _ = world_to_camera(read_model(folder, binary))
    return {image_id: np.column_stack([R, t]) for image_id, (R, t) in poses.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--points", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        synthetic_model(Path(tmp), args.frames, args.points)
        figures = {"benchmark": "colmap_read", "images": args.frames, "points3D": args.points}
        for fmt in ("binary", "text"):
            folder = Path(tmp) / fmt
            ours_s, our_poses = best_of(args.rounds, lambda: ours(folder, fmt == "binary"))
            theirs_s, reconstruction = best_of(args.rounds, lambda: pycolmap.Reconstruction(str(folder)))
            error = max(np.abs(our_poses[i] - im.cam_from_world().matrix()).max()
                        for i, im in reconstruction.images.items())
            size = sum(p.stat().st_size for p in folder.iterdir()) / 1e6
            figures[fmt] = {"model_mb": round(size, 1), "ours_s": round(ours_s, 3), "pycolmap_s": round(theirs_s, 3),
                            "ratio": round(theirs_s / ours_s, 2), "max_pose_error": float(error)}
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

"""The simulator's collection (sources/collect.py): the frame contract, and pose, intrinsics,
depth and instance ids of stored frames that agree with each other."""

import json

import numpy as np
import pyarrow.parquet as pq
from conftest import load_frame

from nrc_data.geometry.camera import backproject_depth, project_points


def test_collect_writes_the_frame_contract(tiny_dataset):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    assert manifest["kind"] == "frames" and manifest["counts"] == {"scenes": 3, "videos": 6, "frames": 72}
    assert [s["path"] for s in manifest["shards"]] == [f"frames/frames-00000{i}.tar" for i in range(3)]
    assert manifest["generator"]["seed"] == 7 and manifest["scene_ranges"] == [[0, 3]]
    import webdataset as wds

    samples = list(wds.WebDataset(str(tiny_dataset / "frames/frames-000001.tar"), shardshuffle=False))
    assert len(samples) == 24
    assert samples[0]["__key__"] == "s000001_v00_t0000" and samples[-1]["__key__"] == "s000001_v01_t0011"
    assert {"rgb.jpg", "depth.png", "inst.png", "json"} <= set(samples[0])


def test_surfaces_seen_from_two_frames_carry_the_same_instance_ids(tiny_dataset):
    rows = pq.read_table(tiny_dataset / "frames.parquet").to_pylist()
    by_video = {}
    for row in rows:
        by_video.setdefault((row["scene"], row["video"]), []).append(row)
    matched = agree = 0
    for frames in by_video.values():
        for a, b in zip(frames, frames[2:]):
            rec_a, depth_a, inst_a = load_frame(tiny_dataset, a)
            rec_b, depth_b, inst_b = load_frame(tiny_dataset, b)
            valid = depth_a > 0
            pts = backproject_depth(depth_a, np.array(rec_a["K"]), np.array(rec_a["cam2world"]))[valid]
            uv, z = project_points(pts, np.array(rec_b["K"]), np.array(rec_b["cam2world"]))
            u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            w, h = rec_b["width"], rec_b["height"]
            inside = (z > 0) & (u >= 1) & (v >= 1) & (u < w - 1) & (v < h - 1)
            u, v, z, ids_a = u[inside], v[inside], z[inside], inst_a[valid][inside]
            # Same surface: B's depth at the projected pixel matches the point's depth in B;
            # away from edges: B's 3x3 neighbourhood is one instance (sampling is per pixel).
            same = np.abs(depth_b[v, u] - z) < 0.01 + 0.01 * z
            ring = np.stack([inst_b[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], 1)
            same &= (ring == ring[:, :1]).all(1)
            matched += same.sum()
            agree += (ids_a[same] == inst_b[v, u][same]).sum()
    assert matched > 0.2 * (len(rows) - 4 * len(by_video)) * 48 * 48
    assert agree / matched > 0.999


def test_records_list_exactly_the_instances_in_inst_png(tiny_dataset):
    for row in pq.read_table(tiny_dataset / "frames.parquet").to_pylist()[:20]:
        record, depth, inst = load_frame(tiny_dataset, row)
        assert {int(k) for k in record["instances"]} == set(np.unique(inst).tolist()) - {0}
        assert (depth > 0).all()  # closed rooms: every pixel sees a surface
        assert depth.max() < 20


def test_stored_normals_agree_with_normals_from_the_stored_depth_on_face_interiors(normal_dataset):
    """The reference: each pixel's point back-projected from depth.png, and the normal of the plane
    through its neighbours' points (central differences), against normal.png, where the pixel and
    its 8 neighbours see one face (one instance, one stored normal)."""
    from nrc_data.contract.reader import FrameReader
    from nrc_data.geometry.camera import pixel_directions

    angles = []
    with FrameReader(normal_dataset) as reader:
        for row in pq.read_table(normal_dataset / "frames.parquet").to_pylist():
            frame = reader.frame(row)
            h, w = frame.depth.shape
            points = pixel_directions(np.array(frame.record["K"]), w, h) * frame.depth[..., None]  # camera frame
            reference = np.cross(points[1:-1, 2:] - points[1:-1, :-2], points[2:, 1:-1] - points[:-2, 1:-1])
            reference /= np.linalg.norm(reference, axis=-1, keepdims=True)
            reference *= -np.sign((reference * points[1:-1, 1:-1]).sum(-1, keepdims=True))  # facing the camera
            one_face = np.ones((h - 2, w - 2), bool)
            for dv in (0, 1, 2):
                for du in (0, 1, 2):
                    one_face &= frame.inst[dv:h - 2 + dv, du:w - 2 + du] == frame.inst[1:-1, 1:-1]
                    one_face &= (frame.normal[dv:h - 2 + dv, du:w - 2 + du] == frame.normal[1:-1, 1:-1]).all(-1)
            stored = frame.normal[1:-1, 1:-1][one_face]
            cosine = np.clip((reference[one_face] * stored).sum(-1), -1, 1)
            angles.append(np.degrees(np.arccos(cosine)))
    angles = np.concatenate(angles)
    assert len(angles) > 0.5 * 20 * 62 * 62  # most pixels lie inside a face
    assert np.median(angles) < 2 and np.mean(angles < 10) > 0.9

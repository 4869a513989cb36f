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

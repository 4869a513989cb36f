"""The THOR backend (sources/thor.py), driven against a stand-in controller built on our own
simulator (conftest.FakeController: THOR cannot run here), and the live controller when ai2thor
is installed; THOR's camera conventions on known answers."""

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import FakeController, load_frame, lock_holder

from nrc_data.datasets.verify import verify
from nrc_data.geometry.camera import backproject_depth, project_points, rigid_mask
from nrc_data.run.lock import DirectoryBusy
from nrc_data.sim.planner import PlannerConfig
from nrc_data.sources.thor import collect_thor, thor_cam2world, thor_intrinsics


def test_the_planner_drives_a_thor_controller_into_a_consistent_dataset(tmp_path):
    cfg = PlannerConfig(look_updown=True)
    manifest = collect_thor(FakeController, tmp_path / "d", ["Fake0", "Fake1"], videos=2, actions=30, cfg=cfg)
    assert manifest["counts"] == {"scenes": 2, "videos": 4, "frames": 120}
    assert verify(tmp_path / "d", decode=True).ok
    assert "Wall" in manifest["classes"].values() and "Floor" in manifest["classes"].values()
    assert manifest["sources"] == {"0": {"name": "Fake0", "videos": ["Fake0/0", "Fake0/1"]},
                                   "1": {"name": "Fake1", "videos": ["Fake1/0", "Fake1/1"]}}  # splits keyed by name
    # The same check as the simulator's: surfaces seen twice carry the same instance ids.

    rows = pq.read_table(tmp_path / "d/frames.parquet").to_pylist()
    matched = agree = moved = blocked = 0
    for a, b in zip(rows, rows[1:]):
        if (a["scene"], a["video"]) != (b["scene"], b["video"]):
            continue
        # The planner's idea of where MoveAhead goes matches THOR's: its moves are not refused.
        blocked += a["action"] == "MoveAhead" and a["cam2world"] == b["cam2world"]
        ra, da, ia = load_frame(tmp_path / "d", a)
        rb, db, ib = load_frame(tmp_path / "d", b)
        moved += ra["cam2world"] != rb["cam2world"]
        pts = backproject_depth(da, np.array(ra["K"]), np.array(ra["cam2world"]))[da > 0]
        uv, z = project_points(pts, np.array(rb["K"]), np.array(rb["cam2world"]))
        u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (z > 0) & (u >= 1) & (v >= 1) & (u < 47) & (v < 47)
        u, v, z, ids = u[ok], v[ok], z[ok], ia[da > 0][ok]
        same = np.abs(db[v, u] - z) < 0.01 + 0.01 * z
        matched += same.sum()
        agree += (ids[same] == ib[v, u][same]).sum()
    assert moved > 20 and matched > 1000 and agree / matched > 0.98
    assert blocked <= 2


@pytest.mark.parametrize("theta,phi", [(0.0, 0.0), (90.0, 0.0), (210.0, 30.0), (300.0, -30.0)])
def test_the_planner_yaw_of_a_thor_rotation_gives_the_same_camera(theta, phi):
    from nrc_data.geometry.camera import pose_from_heading
    from nrc_data.sources.thor import planner_yaw

    thor = thor_cam2world({"x": 1.0, "y": 1.5, "z": 2.0}, theta, phi)
    ours = pose_from_heading([1.0, 1.5, -2.0], planner_yaw(theta), phi)
    np.testing.assert_allclose(ours, thor, atol=1e-12)


def test_a_resumed_thor_collection_keeps_class_ids(tmp_path):
    cfg = PlannerConfig()
    first = collect_thor(FakeController, tmp_path / "a", ["Fake0", "Fake1"], videos=1, actions=5, cfg=cfg)
    (tmp_path / "a/frames/frames-000001.tar").unlink()
    again = collect_thor(FakeController, tmp_path / "a", ["Fake0", "Fake1"], videos=1, actions=5, cfg=cfg)
    assert again == first


def test_the_live_thor_controller_when_installed(tmp_path):
    pytest.importorskip("ai2thor.controller")
    from nrc_data.sources.thor import controller_factory

    cfg = PlannerConfig()
    manifest = collect_thor(controller_factory(64, 64, 90.0, cfg), tmp_path / "d", ["FloorPlan1"], videos=1,
                            actions=10, cfg=cfg)
    assert manifest["counts"]["frames"] == 10 and verify(tmp_path / "d").ok


def test_thor_conversion_on_known_answers():
    pose = thor_cam2world({"x": 1.0, "y": 0.9, "z": 2.0}, 90.0, 0.0)  # turned to THOR's +x
    assert rigid_mask(pose).all()
    assert pose[:3, 2] == pytest.approx([1, 0, 0])  # looks along +x
    assert pose[:3, 1] == pytest.approx([0, -1, 0])  # camera down is world down
    assert pose[:3, 3] == pytest.approx([1.0, 0.9, -2.0])  # world z flipped
    down = thor_cam2world({"x": 0.0, "y": 1.5, "z": 0.0}, 0.0, 30.0)  # looking down 30 degrees
    assert rigid_mask(down).all()
    assert np.linalg.det(down[:3, :3]) == pytest.approx(1.0)
    assert down[:3, 2] == pytest.approx([0, -0.5, -np.cos(np.radians(30))])
    K = thor_intrinsics(60.0, 256, 128)
    assert K[0, 0] == K[1, 1] == pytest.approx(64 / np.tan(np.radians(30))) and K[0, 2] == 128 and K[1, 2] == 64


def test_thor_collection_refuses_a_held_directory(tmp_path):
    proc = lock_holder(tmp_path / "out")
    try:
        with pytest.raises(DirectoryBusy):  # before the controller is touched: None would fail
            collect_thor(None, tmp_path / "out", ["FloorPlan1"], 1, 2, PlannerConfig())
    finally:
        proc.kill()
        proc.wait()

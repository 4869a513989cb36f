"""The THOR backend, driven against a stand-in controller built on our own simulator (THOR
cannot run here), and the live controller when ai2thor is installed."""

import math
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_consistency import load

from nrc_data.datasets.verify import verify
from nrc_data.geometry.camera import backproject_depth, project_points
from nrc_data.sim.planner import FreeSpace, PlannerConfig
from nrc_data.sim.render import BoxRenderer
from nrc_data.sim.scene import make_scene
from nrc_data.sources.thor import collect_thor, thor_cam2world, thor_intrinsics


class FakeController:
    """THOR's controller API over a procedural scene: the world is THOR's (left-handed), i.e.
    our scene with z flipped; rotation.y turns right; horizon positive looks down."""

    def __init__(self, size=48, fov=90.0):
        self.size, self.fov = size, fov

    def reset(self, scene):
        self.scene = make_scene(9, int(scene.removeprefix("Fake")))
        self.free = FreeSpace(self.scene, 0.2)
        self.renderer = BoxRenderer(self.scene, thor_intrinsics(self.fov, self.size, self.size), self.size, self.size)
        self.agent = {"x": 0.0, "y": 0.9, "z": 0.0, "yaw": 0.0, "horizon": 0.0}
        return self._event(True)

    def step(self, action, **kw):
        a = self.agent
        ok = True
        if action == "GetReachablePositions":
            cells = np.argwhere(self.free.coarse)
            positions = [{"x": (i + 0.5) * 0.25, "y": 0.9, "z": -(k + 0.5) * 0.25} for i, k in cells]
            return self._event(True, positions)
        if action == "TeleportFull":
            a.update(x=kw["x"], z=kw["z"], yaw=kw["rotation"]["y"], horizon=kw["horizon"])
        elif action == "MoveAhead":
            t = math.radians(a["yaw"])
            x, z = a["x"] + kw["moveMagnitude"] * math.sin(t), a["z"] + kw["moveMagnitude"] * math.cos(t)
            ok = self.free.segment_clear(a["x"], -a["z"], x, -z)
            if ok:
                a.update(x=x, z=z)
        elif action in ("RotateLeft", "RotateRight"):
            a["yaw"] = (a["yaw"] + (kw["degrees"] if action == "RotateRight" else -kw["degrees"])) % 360
        elif action in ("LookUp", "LookDown"):
            a["horizon"] += kw["degrees"] if action == "LookDown" else -kw["degrees"]
        return self._event(ok)

    def _event(self, ok, ret=None):
        a = self.agent
        camera = {"x": a["x"], "y": 1.5, "z": a["z"]}
        out = self.renderer.render(thor_cam2world(camera, a["yaw"], a["horizon"]))
        ids = np.unique(out.instance)
        colours = {int(i): (int(i) * 37 % 256, int(i) * 91 % 256, int(i) // 7 % 256) for i in ids if i}
        seg = np.zeros((self.size, self.size, 3), np.uint8)
        for i, c in colours.items():
            seg[out.instance == i] = c
        names = self.scene.instance_class
        object_id = {c: f"{names[i]}|{i}" for i, c in colours.items()}
        objects = [{"objectId": f"{names[i]}|{i}", "objectType": names[i]} for i in colours if names[i] != "Wall"]
        metadata = {"agent": {"position": {"x": a["x"], "y": 0.9, "z": a["z"]}, "rotation": {"x": 0, "y": a["yaw"], "z": 0},
                              "cameraHorizon": a["horizon"]},
                    "cameraPosition": camera, "fov": self.fov, "objects": objects, "lastActionSuccess": ok,
                    "actionReturn": ret}
        return SimpleNamespace(frame=out.rgb, depth_frame=out.depth, instance_segmentation_frame=seg,
                               color_to_object_id=object_id, metadata=metadata)

    @property
    def last_event(self):
        return self._event(True)

    def stop(self):
        self.scene = None


def test_the_planner_drives_a_thor_controller_into_a_consistent_dataset(tmp_path):
    cfg = PlannerConfig(look_updown=True)
    manifest = collect_thor(FakeController, tmp_path / "d", ["Fake0", "Fake1"], videos=2, actions=30, cfg=cfg)
    assert manifest["counts"] == {"scenes": 2, "videos": 4, "frames": 120}
    assert verify(tmp_path / "d", decode=True).ok
    assert "Wall" in manifest["classes"].values() and "Floor" in manifest["classes"].values()
    # The same check as the simulator's: surfaces seen twice carry the same instance ids.

    rows = pq.read_table(tmp_path / "d/frames.parquet").to_pylist()
    matched = agree = moved = blocked = 0
    for a, b in zip(rows, rows[1:]):
        if (a["scene"], a["video"]) != (b["scene"], b["video"]):
            continue
        # The planner's idea of where MoveAhead goes matches THOR's: its moves are not refused.
        blocked += a["action"] == "MoveAhead" and a["cam2world"] == b["cam2world"]
        ra, da, ia = load(tmp_path / "d", a)
        rb, db, ib = load(tmp_path / "d", b)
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


def test_ingest_ai2thor_without_ai2thor_says_what_to_install(tmp_path):
    try:
        import ai2thor  # noqa: F401
    except ImportError:
        from click.testing import CliRunner

        from cli.data import main

        result = CliRunner().invoke(main, ["ingest", "FloorPlan1", "--format", "ai2thor", "--out", str(tmp_path / "d")])
        assert result.exit_code == 2 and "pip install 'nrc[thor]'" in result.output

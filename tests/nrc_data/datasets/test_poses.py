"""The pose check (datasets/poses.py) on captures rendered with known cameras, each error made
by hand in one frame's record: a pose replaced by another frame's, a transposed rotation, a
wrong focal length. The feature path on an object capture at 256 px (without depth), the depth
warp on a planner walk whose walls are too plain for SIFT; right captures pass."""

import functools

import numpy as np
import pytest
from conftest import object_capture, write_scenes

from nrc_data.datasets.pose_judge import PairFigures, name_frames
from nrc_data.datasets.poses import PoseCheckConfig, check_poses, nearest_views
from nrc_data.sim.planner import PlannerConfig
from nrc_data.sources.collect import CollectConfig, render_scene

BAD = 5  # the frame whose record is changed


@functools.cache
def orbit():
    return object_capture(views=10, size=256)


@functools.cache
def walk():
    """A planner walk at 256 px, scene 2 of seed 7: plain walls, few SIFT features."""
    cfg = CollectConfig(scenes=3, videos_per_scene=1, actions=12, seed=7, resolution=256,
                        planner=PlannerConfig(look_updown=True))
    return list(render_scene(cfg, 2))


def in_scene(frames, scene):
    return [type(f)({**f.record, "scene": scene}, dict(f.fields)) for f in frames]


def pose_of(frames, t):
    return lambda record: record.__setitem__("cam2world", frames[t].record["cam2world"])


def transposed(record):
    pose = np.array(record["cam2world"])
    pose[:3, :3] = pose[:3, :3].T
    record["cam2world"] = pose.tolist()


def focal_times(factor):
    def edit(record):
        K = np.array(record["K"])
        K[0, 0] *= factor
        K[1, 1] *= factor
        record["K"] = K.tolist()
    return edit


def named(report):
    return {s.scene: [n["key"] for n in s.named] for s in report.scenes}


def bad_key(scene):
    return f"s{scene:06d}_v00_t{BAD:04d}"


def test_features_name_each_known_error_and_pass_the_right_capture(tmp_path):
    errors = {1: pose_of(orbit(), BAD + 3), 2: transposed, 3: focal_times(1.15)}
    scenes = {s: in_scene(orbit(), s) for s in range(4)}
    report = check_poses(write_scenes(tmp_path / "d", scenes, {(s, BAD): e for s, e in errors.items()}, depth=False))
    assert named(report) == {0: [], 1: [bad_key(1)], 2: [bad_key(2)], 3: [bad_key(3)]}
    assert not report.ok and not any(s.suspect for s in report.scenes)
    right = report.scenes[0]
    assert right.measured == 10 and right.epipolar_px["median"] < 0.5 and right.warp_ratio is None
    frames = {f.key: f for f in report.frames}
    for scene in (1, 2, 3):
        kind = report.scenes[scene].named[0]["kind"]
        assert kind == "epipolar_px" and frames[bad_key(scene)].epipolar_px > 3 * right.epipolar_px["p90"]
    # its neighbours keep their own figures: their pairs with the wrong frame are left out
    assert max(frames[f"s000001_v00_t{t:04d}"].epipolar_px for t in (BAD - 1, BAD + 1)) < 1.0


def test_where_features_are_too_few_the_depth_warp_names_the_error(tmp_path):
    scenes = {0: in_scene(walk(), 0), 1: in_scene(walk(), 1), 2: in_scene(walk(), 2)}
    edits = {(1, BAD): pose_of(walk(), BAD + 6), (2, BAD): focal_times(1.3)}
    report = check_poses(write_scenes(tmp_path / "d", scenes, edits))
    assert named(report) == {0: [], 1: [bad_key(1)], 2: [bad_key(2)]}
    assert all(n["kind"] == "warp_ratio" for s in report.scenes for n in s.named)
    assert report.scenes[0].warp_ratio["median"] < 0.3
    unmeasured = check_poses(write_scenes(tmp_path / "plain", scenes, edits, depth=False))
    statuses = {f.status for f in unmeasured.frames}
    assert unmeasured.ok and "unmeasured" in statuses and "named" not in statuses  # no depth: not a pass, not a failure


def test_a_scene_whose_every_pose_is_wrong_is_named_as_a_whole(tmp_path):
    def opengl(record):  # the OpenGL camera stored as if OpenCV: y and z flipped
        record["cam2world"] = (np.array(record["cam2world"]) @ np.diag([1.0, -1.0, -1.0, 1.0])).tolist()

    frames = orbit()
    report = check_poses(write_scenes(tmp_path / "d", {0: frames}, {(0, t): opengl for t in range(len(frames))},
                                      depth=False))
    assert report.scenes[0].suspect and "every pose of the scene is suspect" in report.scenes[0].suspect
    assert not report.ok


def test_the_same_data_give_the_same_report_whatever_the_workers(tmp_path):
    root = write_scenes(tmp_path / "d", {0: orbit()[:6]}, {(0, 2): transposed})
    one, two = check_poses(root), check_poses(root, workers=2)
    assert one.to_dict() == two.to_dict()


def pair(a, b, value):
    return PairFigures(a, b, inliers=50, epipolar_px=value)


def test_of_a_wrong_frame_and_a_neighbour_sharing_its_one_measured_pair_the_wrong_frame_is_named():
    # b is wrong: its pairs with a and c are bad; c's only measured pair is the one with b
    pairs = [pair("a", "b", 40.0), pair("b", "c", 45.0), pair("a", "d", 0.3), pair("d", "e", 0.2), pair("a", "e", 0.4)]
    of_frame = {k: [p for p in pairs if k in (p.a, p.b)] for k in "abcde"}
    assert name_frames(of_frame, {"epipolar_px": 2.3, "warp_ratio": None}) == [
        {"key": "b", "kind": "epipolar_px", "figure": 40.0}]  # the lower median of 40 and 45


@pytest.mark.parametrize("field,value", [("views", -1), ("min_inliers", 7), ("ratio", 1.0), ("max_angle", 0.0)])
def test_settings_out_of_range_are_refused(field, value):
    with pytest.raises(ValueError, match=f"`{field}`"):
        PoseCheckConfig(**{field: value})


def test_the_warp_of_a_wall_seen_from_two_places_is_exact_and_no_motion_is_the_shifted_difference():
    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.datasets.poses import warp_errors

    w, h, f, z, d = 64, 32, 100.0, 2.0, 0.1  # a wall at z = 2 m, cameras 0.1 m apart: 5 px of shift
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    u = np.arange(w) + 0.5

    def frame(x, t):  # the wall's colour is a function of world x alone
        world_x = (u - w / 2) / f * z + x
        row = (128 + 100 * np.sin(2 * np.pi * world_x / 0.37)).round().astype(np.uint8)
        pose = np.eye(4)
        pose[0, 3] = x
        return Frame(frame_record(0, 0, t, "Test", K, pose, w, h),
                     {"rgb": np.repeat(np.repeat(row[None, :, None], h, 0), 3, 2), "depth": np.full((h, w), z, np.float32)})

    a, b = frame(0.0, 0), frame(d, 1)
    warp, still, overlap = warp_errors(a, b)
    shift = int(f * d / z)
    assert warp == 0.0 and overlap == (w - shift) / w
    # A's pixels from column 5 land in B, B's up to column w - 5 in A: the same columns compared unmoved
    expected = np.abs(a.rgb[:, shift:].astype(int) - b.rgb[:, shift:]).mean() / 2 + \
        np.abs(b.rgb[:, :w - shift].astype(int) - a.rgb[:, :w - shift]).mean() / 2
    assert still == pytest.approx(expected)


def test_each_frames_nearest_views_are_the_closest_centres_within_the_angle_one_pose_at_a_time():
    from conftest import sphere_views

    poses = sphere_views(40, seed=3)
    got = nearest_views(poses, 3, 50.0, block=7)  # blocks that cut across frames
    expected = []
    for f, frame in enumerate(poses):
        ranked = []
        for v, view in enumerate(poses):
            cos = float(np.clip(frame[:3, 2] @ view[:3, 2], -1, 1))
            if v != f and np.degrees(np.arccos(cos)) <= 50.0:
                ranked.append((float(np.linalg.norm(frame[:3, 3] - view[:3, 3])), v))
        expected += [(f, v) for _, v in sorted(ranked)[:3]]
    assert got == expected

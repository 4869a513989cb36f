"""nrc-data ingest as a user runs it: transforms.json and RGB-D folder imports (round trips,
conversions with known answers, bad input named by file and frame in one line), IDR and LLFF
captures of unpadded names (--frame-order), and ai2thor without AI2-THOR."""

import json
import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import capture_writers as fixtures
from capture_writers import truncated
from click.testing import CliRunner
from conftest import PATHOLOGICAL_JSON, read_field, tree_bytes

from cli.data import main
from nrc_data.contract.codecs import decode_png16
from nrc_data.geometry.camera import backproject_depth, project_points, rigid_mask


def run(*args):
    quiet = ["--no-progress"] if args[0] == "ingest" else []  # the bar's lines would mix with the one-line errors
    return CliRunner().invoke(main, [str(a) for a in args] + quiet)


def records(root):
    rows = pq.read_table(root / "frames.parquet").to_pylist()
    return rows, [json.loads(read_field(root, r, "json")) for r in rows]


def video_records(root, scene, video):
    rows, recs = records(root)
    return [r for r in recs if (r["scene"], r["video"]) == (scene, video)]


def test_transforms_json_round_trip_preserves_poses(tiny_dataset, exported, tmp_path):
    result = run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "d")
    assert result.exit_code == 0, result.output
    assert run("verify", tmp_path / "d", "--decode").exit_code == 0
    original = video_records(tiny_dataset, 1, 0)
    _, imported = records(tmp_path / "d")
    assert len(imported) == len(original)
    for a, b in zip(original, imported):
        np.testing.assert_allclose(b["cam2world"], a["cam2world"], atol=1e-9)
        np.testing.assert_allclose(b["K"], a["K"], atol=1e-9)
    assert run("export", tmp_path / "d", "--format", "transforms-json", "--out", tmp_path / "tj2").exit_code == 0
    first = json.loads((exported / "transforms.json").read_text())["frames"]
    second = json.loads((tmp_path / "tj2/transforms.json").read_text())["frames"]
    for a, b in zip(first, second):
        np.testing.assert_allclose(b["transform_matrix"], a["transform_matrix"], atol=1e-5)


def test_a_simulated_sequence_exported_and_reimported_reprojects(exported, tmp_path):
    assert run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "d").exit_code == 0
    rows, recs = records(tmp_path / "d")
    agree = total = 0
    for i in range(0, 9):
        a, b = (rows[i], recs[i]), (rows[i + 2], recs[i + 2])
        da = decode_png16(read_field(tmp_path / "d", a[0], "depth")) * 1e-3
        db = decode_png16(read_field(tmp_path / "d", b[0], "depth")) * 1e-3
        pts = backproject_depth(da, np.array(a[1]["K"]), np.array(a[1]["cam2world"])).reshape(-1, 3)
        uv, z = project_points(pts, np.array(b[1]["K"]), np.array(b[1]["cam2world"]))
        u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (z > 0) & (u >= 0) & (v >= 0) & (u < 48) & (v < 48)
        total += inside.sum()
        agree += (np.abs(db[v[inside], u[inside]] - z[inside]) < 0.05 + 0.02 * z[inside]).sum()
    assert total > 0 and agree / total > 0.85  # the rest: occlusions and edges


def test_distorted_images_are_undistorted_to_the_same_intrinsics(exported, tmp_path):
    doc = json.loads((exported / "transforms.json").read_text())
    doc["k1"], doc["k2"] = 0.1, 0.0
    (exported / "transforms.json").write_text(json.dumps(doc))
    assert run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "d").exit_code == 0
    rows, recs = records(tmp_path / "d")
    assert recs[0]["K"] == [[doc["frames"][0]["fl_x"], 0.0, doc["frames"][0]["cx"]],
                            [0.0, doc["frames"][0]["fl_y"], doc["frames"][0]["cy"]], [0.0, 0.0, 1.0]]
    original = cv2.imread(str(exported / doc["frames"][0]["file_path"]))
    again = cv2.imdecode(np.frombuffer(read_field(tmp_path / "d", rows[0], "rgb"), np.uint8), cv2.IMREAD_COLOR)
    assert np.abs(original.astype(int) - again).mean() > 2  # the image was remapped


def test_missing_images_fail_unless_skipped(exported, tmp_path):
    doc = json.loads((exported / "transforms.json").read_text())
    (exported / doc["frames"][3]["file_path"]).unlink()
    result = run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "d")
    assert result.exit_code == 2 and "frame 3" in result.output and "image missing" in result.output
    result = run("ingest", exported / "transforms.json", "--format", "transforms-json", "--out", tmp_path / "e", "--skip-missing")
    assert result.exit_code == 0 and "skipped 1" in result.output
    assert records(tmp_path / "e")[0].__len__() == len(doc["frames"]) - 1


@pytest.mark.parametrize("damage,message", [
    (lambda doc, d: doc["frames"][2].__setitem__("transform_matrix", (np.eye(4) * 2).tolist()), "not a rigid transform"),
    (lambda doc, d: [cv2.imwrite(str(d / doc["frames"][4]["file_path"]), np.zeros((10, 12, 3), np.uint8)),
                     doc["frames"][4].update(cx=6.0, cy=5.0)]
     + [(f.pop("w"), f.pop("h"), f.pop("depth_file_path")) for f in doc["frames"]], "pass --resize"),
    (lambda doc, d: [f.pop("fl_x") for f in doc["frames"]], "no intrinsics"),
    (lambda doc, d: [f.__setitem__("w", 80) for f in doc["frames"]], "the file says w 80"),
    (lambda doc, d: doc.__setitem__("camera_model", "OPENCV_FISHEYE"), "not supported"),
    (lambda doc, d: doc["frames"][1].__setitem__("transform_matrix", [[1, 2], [3]]), "not a 4x4 matrix"),
    (lambda doc, d: doc["frames"][3].__setitem__("fl_x", float("nan")), "fl_x must be finite"),
    (lambda doc, d: doc["frames"][1]["transform_matrix"][2].__setitem__(3, float("nan")),
     "the pose must be finite, got nan at index [2, 3]"),  # the file's own entry, not [2, 0] after the axis flip
    (lambda doc, d: doc["frames"][2].__setitem__("transform_matrix", [[1e308, -1e308, 0, 0], [1e308, 1e308, 0, 0],
                                                                      [0, 0, 1, 0], [0, 0, 0, 1]]), "not a rotation"),
    (lambda doc, d: doc["frames"][2].__setitem__("file_path", 5), "file_path must be a path"),  # was a TypeError traceback
    (lambda doc, d: doc["frames"][2].__setitem__("depth_file_path", ["a.png"]), "depth_file_path must be a path"),
])
def test_bad_transforms_json_input_names_the_frame(exported, tmp_path, damage, message):
    doc = json.loads((exported / "transforms.json").read_text())
    damage(doc, exported)
    (exported / "transforms.json").write_text(json.dumps(doc))
    result = run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "d")
    assert result.exit_code == 2 and message in result.output and "frame" in result.output
    assert len(result.output.strip().splitlines()) == 1


def rgbd_folder(tiny_dataset, out, scene=0, video=0, frames=6):
    """The first ``frames`` frames of a video of the tiny dataset as a 7-Scenes style folder."""
    out.mkdir(parents=True)
    rows, recs = records(tiny_dataset)
    picked = [(row, rec) for row, rec in zip(rows, recs) if (rec["scene"], rec["video"]) == (scene, video)][:frames]
    for i, (row, rec) in enumerate(picked):
        (out / f"frame-{i:06d}.color.jpg").write_bytes(read_field(tiny_dataset, row, "rgb"))
        (out / f"frame-{i:06d}.depth.png").write_bytes(read_field(tiny_dataset, row, "depth"))
        np.savetxt(out / f"frame-{i:06d}.pose.txt", np.array(rec["cam2world"]))
    np.savetxt(out / "camera-intrinsics.txt", np.array(picked[0][1]["K"]))
    return out, [rec for _, rec in picked]


def test_rgbd_folder_imports_frames_in_index_order(tiny_dataset, tmp_path):
    src, recs = rgbd_folder(tiny_dataset, tmp_path / "seq")
    result = run("ingest", src, "--format", "rgbd-folder", "--intrinsics", src / "camera-intrinsics.txt", "--out", tmp_path / "d")
    assert result.exit_code == 0, result.output
    _, imported = records(tmp_path / "d")
    for a, b in zip(recs, imported):
        np.testing.assert_allclose(b["cam2world"], a["cam2world"], atol=1e-9)
    K = recs[0]["K"]
    result = run("ingest", src, "--format", "rgbd-folder", "--fx", K[0][0], "--fy", K[1][1], "--cx", K[0][2],
                 "--cy", K[1][2], "--out", tmp_path / "e", "--resize", "24x24")
    assert result.exit_code == 0 and records(tmp_path / "e")[1][0]["K"][0][0] == pytest.approx(K[0][0] / 2)
    # both ways at once: fx..cy were ignored beside the file, and the manifest recorded both
    result = run("ingest", src, "--format", "rgbd-folder", "--intrinsics", src / "camera-intrinsics.txt",
                 "--fx", 100, "--out", tmp_path / "f")
    assert result.exit_code == 2 and result.output.strip().endswith(
        "ingest: error: rgbd-folder takes --intrinsics FILE or --fx --fy --cx --cy, not both")
    assert not (tmp_path / "f").exists()


def test_bad_rgbd_folder_input(tiny_dataset, tmp_path):
    src, _ = rgbd_folder(tiny_dataset, tmp_path / "seq")
    np.savetxt(src / "frame-000004.pose.txt", np.full((4, 4), -np.inf))  # ScanNet's lost tracking
    result = run("ingest", src, "--format", "rgbd-folder", "--intrinsics", src / "camera-intrinsics.txt", "--out", tmp_path / "s")
    assert result.exit_code == 2 and "frame-000004" in result.output
    result = run("ingest", src, "--format", "rgbd-folder", "--intrinsics", src / "camera-intrinsics.txt",
                 "--out", tmp_path / "s", "--skip-missing")
    assert result.exit_code == 0 and "skipped 1" in result.output and "5 frames" in result.output
    (tmp_path / "bad.txt").write_text("1 2\n3")
    result = run("ingest", src, "--format", "rgbd-folder", "--intrinsics", tmp_path / "bad.txt", "--out", tmp_path / "d")
    assert result.exit_code == 2 and "bad.txt" in result.output
    result = run("ingest", src, "--format", "rgbd-folder", "--out", tmp_path / "d")
    assert result.exit_code == 2 and "--intrinsics" in result.output
    np.savetxt(src / "frame-000004.pose.txt", np.eye(4))
    (src / "frame-000002.pose.txt").unlink()
    result = run("ingest", src, "--format", "rgbd-folder", "--intrinsics", src / "camera-intrinsics.txt", "--out", tmp_path / "d")
    assert result.exit_code == 2 and "frame-000002" in result.output and "pose.txt missing" in result.output


def test_frames_without_depth_are_valid_and_shard_refuses_covisibility(exported, tmp_path):
    doc = json.loads((exported / "transforms.json").read_text())
    for f in doc["frames"]:
        f.pop("depth_file_path")
    (exported / "transforms.json").write_text(json.dumps(doc))
    assert run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "d").exit_code == 0
    assert run("verify", tmp_path / "d").exit_code == 0
    result = run("shard", tmp_path / "d", "--out", tmp_path / "p", "--min-covisibility", 0.5)
    assert result.exit_code == 2 and "needs depth" in result.output


def test_rgba_images_are_composited_on_white_and_an_empty_import_is_refused(exported, tmp_path):
    doc = json.loads((exported / "transforms.json").read_text())
    path = exported / doc["frames"][0]["file_path"]
    rgba = np.zeros((48, 48, 4), np.uint8)  # fully transparent
    cv2.imwrite(str(path.with_suffix(".png")), rgba)
    path.unlink()
    doc["frames"][0]["file_path"] = doc["frames"][0]["file_path"].rsplit(".", 1)[0]  # NeRF-synthetic style
    (exported / "transforms.json").write_text(json.dumps(doc))
    assert run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "d").exit_code == 0
    rows, _ = records(tmp_path / "d")
    first = cv2.imdecode(np.frombuffer(read_field(tmp_path / "d", rows[0], "rgb"), np.uint8), cv2.IMREAD_COLOR)
    assert first.mean() > 250
    for f in doc["frames"]:
        f["file_path"] = "nowhere/" + f["file_path"]
    (exported / "transforms.json").write_text(json.dumps(doc))
    result = run("ingest", exported, "--format", "transforms-json", "--out", tmp_path / "e", "--skip-missing")
    assert result.exit_code == 2 and "no frame to import" in result.output


def ingest_tj(src, out, *args):
    return run("ingest", src, "--format", "transforms-json", "--out", out, *args)


def one_line(result):
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    return lines[0]


def edit_doc(exported, edit):
    doc = json.loads((exported / "transforms.json").read_text())
    edit(doc)
    (exported / "transforms.json").write_text(json.dumps(doc))
    return doc


@pytest.mark.parametrize("key,value", [("k1", float("nan")), ("p2", float("inf")), ("k3", float("-inf")),
                                       ("cx", float("nan")), ("fl_y", float("inf"))])
def test_non_finite_intrinsics_and_distortion_are_refused_naming_the_file(exported, tmp_path, key, value):
    edit_doc(exported, lambda doc: doc["frames"][2].__setitem__(key, value))
    line = one_line(ingest_tj(exported, tmp_path / "d"))
    assert "transforms.json frame 2" in line and key in line and "finite" in line


@pytest.mark.parametrize("angle", [0.0, float("nan"), math.pi, -1.0])
def test_a_camera_angle_outside_zero_to_pi_is_refused_not_a_traceback(exported, tmp_path, angle):
    def edit(doc):
        for f in doc["frames"]:
            f.pop("fl_x"), f.pop("fl_y")
        doc["camera_angle_x"] = angle
    edit_doc(exported, edit)
    line = one_line(ingest_tj(exported, tmp_path / "d"))
    assert "transforms.json frame 0" in line and "camera_angle_x" in line


@pytest.mark.parametrize("scale", [0, -1e-3, float("inf"), float("nan"), "mm", None])
def test_a_depth_unit_scale_that_is_not_a_positive_number_is_refused(exported, tmp_path, scale):
    edit_doc(exported, lambda doc: doc.__setitem__("depth_unit_scale_factor", scale))
    line = one_line(ingest_tj(exported, tmp_path / "d"))
    assert "transforms.json" in line and "depth_unit_scale_factor" in line


@pytest.mark.parametrize("scale", [1.0, 5e33, 1e300, 1e-7])  # metres for millimetres; past float32 (numpy warned); below 1 mm
def test_a_depth_unit_scale_that_loses_most_depth_is_refused_naming_the_frame(exported, tmp_path, scale):
    edit_doc(exported, lambda doc: doc.__setitem__("depth_unit_scale_factor", scale))
    line = one_line(ingest_tj(exported, tmp_path / "d"))
    assert "transforms.json frame 0" in line and "depth values" in line and "Warning" not in line


def test_depths_beyond_the_16_bit_range_are_dropped_counted_and_reported(exported, tmp_path):
    doc = edit_doc(exported, lambda doc: doc.__setitem__("depth_unit_scale_factor", 2e-3))
    path = exported / doc["frames"][0]["depth_file_path"]
    mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    mm[:4, :5] = 40000  # 80 m at 2 mm a unit: past 65.535 m
    cv2.imwrite(str(path), mm)
    result = ingest_tj(exported, tmp_path / "d")
    assert result.exit_code == 0, result.output
    assert "dropped 20 depth value(s)" in result.output and "in 1 frame(s)" in result.output
    rows, _ = records(tmp_path / "d")
    stored = decode_png16(read_field(tmp_path / "d", rows[0], "depth")).astype(np.int64)
    expected = np.where(mm.astype(np.int64) * 2 > 65535, 0, mm.astype(np.int64) * 2)
    np.testing.assert_array_equal(stored, expected)


def test_frames_missing_their_depth_when_others_have_it_fail_unless_skipped(exported, tmp_path):
    doc = edit_doc(exported, lambda doc: doc["frames"][5].pop("depth_file_path"))
    (exported / doc["frames"][7]["depth_file_path"]).unlink()
    line = one_line(ingest_tj(exported, tmp_path / "d"))
    assert "frame 5" in line and "depth" in line
    result = ingest_tj(exported, tmp_path / "e", "--skip-missing")
    assert result.exit_code == 0 and "skipped 2" in result.output, result.output
    assert len(records(tmp_path / "e")[0]) == len(doc["frames"]) - 2
    assert run("verify", tmp_path / "e").exit_code == 0


def ingest_rgbd(src, out, *args):
    return run("ingest", src, "--format", "rgbd-folder", "--intrinsics", src / "camera-intrinsics.txt", "--out", out, *args)


def test_a_depth_at_twice_the_images_resolution_imports_with_resize_as_the_refusal_suggests(tiny_dataset, tmp_path):
    """Colour at 24x24, depth at 48x48 (the same view): --resize was suggested, then refused."""
    src, recs = rgbd_folder(tiny_dataset, tmp_path / "seq", frames=3)
    for colour in sorted(src.glob("*.color.jpg")):
        cv2.imwrite(str(colour), cv2.resize(cv2.imread(str(colour)), (24, 24), interpolation=cv2.INTER_AREA))
    np.savetxt(src / "camera-intrinsics.txt", np.diag([0.5, 0.5, 1.0]) @ np.array(recs[0]["K"]))  # the colour's K
    line = one_line(ingest_rgbd(src, tmp_path / "d"))
    assert line.endswith("depth is 48x48, image 24x24: pass --resize (e.g. --resize 24x24) to bring both to one size, "
                         "the depth nearest, if it is the image's view at another resolution; else it must be "
                         "registered to the image")
    result = ingest_rgbd(src, tmp_path / "d", "--resize", "24x24")
    assert result.exit_code == 0, result.output
    rows, imported = records(tmp_path / "d")
    for row, rec in zip(rows, recs):
        depth = decode_png16(read_field(tmp_path / "d", row, "depth"))
        source = decode_png16((src / f"frame-{rec['t']:06d}.depth.png").read_bytes()).reshape(24, 2, 24, 2)
        assert depth.shape == (24, 24) and (depth[:, None, :, None] == source).any(axis=(1, 3)).all()  # of its block


@pytest.mark.parametrize("edit,message", [
    (lambda K: K.__setitem__((0, 1), 0.5), "skew"),
    (lambda K: K.__setitem__((2, 2), 2.0), "last row"),
    (lambda K: K.__setitem__((2, 0), 0.1), "last row"),
])
def test_intrinsics_that_are_not_a_plain_pinhole_are_refused_naming_the_file(tiny_dataset, tmp_path, edit, message):
    src, recs = rgbd_folder(tiny_dataset, tmp_path / "seq")
    K = np.array(recs[0]["K"])
    edit(K)
    np.savetxt(src / "camera-intrinsics.txt", K)
    line = one_line(ingest_rgbd(src, tmp_path / "d"))
    assert "camera-intrinsics.txt" in line and message in line


def test_a_padded_4x4_intrinsics_file_must_be_padded_with_the_identity(tiny_dataset, tmp_path):
    src, recs = rgbd_folder(tiny_dataset, tmp_path / "seq")
    padded = np.eye(4)
    padded[:3, :3] = recs[0]["K"]
    np.savetxt(src / "camera-intrinsics.txt", padded)  # ScanNet's intrinsic_color.txt
    assert ingest_rgbd(src, tmp_path / "d").exit_code == 0
    rows, imported = records(tmp_path / "d")
    assert imported[0]["K"] == recs[0]["K"] and rows[0]["fx"] == recs[0]["K"][0][0]
    padded[0, 3] = 5.0
    np.savetxt(src / "camera-intrinsics.txt", padded)
    line = one_line(ingest_rgbd(src, tmp_path / "e"))
    assert "camera-intrinsics.txt" in line and "4x4" in line


@pytest.mark.parametrize("remove,message", [("frame-000003.color.jpg", "color"), ("frame-000002.depth.png", "depth.png")])
def test_a_frame_missing_its_colour_image_or_depth_fails_unless_skipped(tiny_dataset, tmp_path, remove, message):
    src, _ = rgbd_folder(tiny_dataset, tmp_path / "seq")
    (src / remove).unlink()
    line = one_line(ingest_rgbd(src, tmp_path / "d"))
    assert remove.split(".")[0] in line and message in line
    result = ingest_rgbd(src, tmp_path / "e", "--skip-missing")
    assert result.exit_code == 0 and "skipped 1" in result.output and "5 frames" in result.output, result.output


def test_slam_poses_a_little_off_orthonormal_are_orthonormalised_and_reported(tiny_dataset, tmp_path):
    from scipy.spatial.transform import Rotation

    src, recs = rgbd_folder(tiny_dataset, tmp_path / "seq")
    rng = np.random.default_rng(0)
    bent = []
    for i, rec in enumerate(recs):  # KinectFusion-style: perturbed by ~1e-4, written with 7 digits
        pose = np.array(rec["cam2world"])
        A = rng.normal(0, 1e-4, (3, 3))
        pose[:3, :3] = pose[:3, :3] @ (np.eye(3) + (A + A.T) / 2)
        np.savetxt(src / f"frame-{i:06d}.pose.txt", pose, fmt="%.7g")
        bent.append(np.loadtxt(src / f"frame-{i:06d}.pose.txt"))
    deviations = [np.abs(p[:3, :3].T @ p[:3, :3] - np.eye(3)).max() for p in bent]
    assert 1e-4 < max(deviations) < 1e-3  # refused as "not a rigid transform" before
    result = ingest_rgbd(src, tmp_path / "d")
    assert result.exit_code == 0, result.output
    worst = int(np.argmax(deviations))
    assert "orthonormalised 6 pose(s)" in result.output
    assert f"largest deviation of R^T R from identity {max(deviations):.1e} ({src} frame-{worst:06d})" in result.output
    _, imported = records(tmp_path / "d")
    for pose, rec in zip(bent, imported):
        stored = np.array(rec["cam2world"])
        assert rigid_mask(stored, tol=1e-12).all()
        np.testing.assert_allclose(stored[:3, :3], Rotation.from_matrix(pose[:3, :3]).as_matrix(), atol=1e-12)
        np.testing.assert_array_equal(stored[:3, 3], pose[:3, 3])
    pose = bent[4].copy()
    pose[:3, :3] *= 1.02  # a scale, not a rotation
    np.savetxt(src / "frame-000004.pose.txt", pose)
    line = one_line(ingest_rgbd(src, tmp_path / "e"))
    assert "frame-000004" in line and "not a rotation" in line


def test_ingest_ai2thor_without_ai2thor_says_what_to_install(tmp_path):
    try:
        import ai2thor  # noqa: F401
    except ImportError:
        from click.testing import CliRunner

        from cli.data import main

        result = CliRunner().invoke(main, ["ingest", "FloorPlan1", "--format", "ai2thor", "--out", str(tmp_path / "d")])
        assert result.exit_code == 2 and "pip install 'nrc[thor]'" in result.output


# --- many scenes, many videos ---------------------------------------------------------------

def seven_scenes(tiny_dataset, root, frames=4):
    """7-Scenes' layout from the tiny dataset: ROOT/<scene>/seq-0N/frame-*, a tiny scene's two
    videos as a scene's two sequences (one world), and one scene of a single video folder."""
    truth = {}
    for scene, name in ((0, "kitchen"), (2, "chess")):
        for video in (0, 1):
            _, recs = rgbd_folder(tiny_dataset, root / name / f"seq-0{video + 1}", scene, video, frames)
            truth[(name, video)] = recs
    _, truth[("fire", 0)] = rgbd_folder(tiny_dataset, root / "fire", 1, 0, frames)
    K = root / "kitchen" / "seq-01" / "camera-intrinsics.txt"
    return truth, K


def test_a_root_of_scenes_and_sequences_imports_a_scene_each_its_sequences_its_videos(tiny_dataset, tmp_path):
    truth, K = seven_scenes(tiny_dataset, tmp_path / "7scenes")
    result = run("ingest", tmp_path / "7scenes", "--format", "rgbd-folder", "--intrinsics", K, "--out", tmp_path / "d")
    assert result.exit_code == 0, result.output
    assert result.output.strip().endswith("d: 3 scene(s), 5 video(s), 20 frames")
    manifest = json.loads((tmp_path / "d/manifest.json").read_text())
    assert {s: (v["name"], v["videos"]) for s, v in manifest["sources"].items()} == {
        "0": ("chess", ["chess/seq-01", "chess/seq-02"]), "1": ("fire", ["fire"]),
        "2": ("kitchen", ["kitchen/seq-01", "kitchen/seq-02"])}  # sorted names
    names = {0: "chess", 1: "fire", 2: "kitchen"}
    _, imported = records(tmp_path / "d")
    for rec in imported:
        original = truth[(names[rec["scene"]], rec["video"])][rec["t"]]
        np.testing.assert_array_equal(rec["cam2world"], original["cam2world"])
        assert rec["source"] == f"frame-{rec['t']:06d}.color.jpg" and rec["schema_version"] == 2
    assert run("shard", tmp_path / "d", "--out", tmp_path / "p", "--window", 2, "--split", "train=0.5,test=0.5",
               "--seed", 3, "--no-progress").exit_code == 0  # (seed 2 puts no scene in test: refused)
    assert run("verify", tmp_path / "d", "--decode").exit_code == 0 and run("verify", tmp_path / "p").exit_code == 0


def test_the_bytes_do_not_depend_on_workers_or_executor(tiny_dataset, tmp_path, ray_cluster):
    _, K = seven_scenes(tiny_dataset, tmp_path / "7scenes", frames=3)
    outs = []
    for i, args in enumerate((["--workers", 1], ["--workers", 2], ["--executor", "ray"])):
        result = run("ingest", tmp_path / "7scenes", "--format", "rgbd-folder", "--intrinsics", K,
                     "--out", tmp_path / f"d{i}", *args)
        assert result.exit_code == 0, result.output
        outs.append(tree_bytes(tmp_path / f"d{i}"))
    assert outs[0] == outs[1] == outs[2]


def test_a_damaged_image_fails_its_scene_leaves_no_dataset_and_the_same_command_resumes(tiny_dataset, tmp_path):
    _, K = seven_scenes(tiny_dataset, tmp_path / "7scenes", frames=3)
    args = ("ingest", tmp_path / "7scenes", "--format", "rgbd-folder", "--intrinsics", K)
    assert run(*args, "--out", tmp_path / "clean").exit_code == 0
    image = tmp_path / "7scenes/kitchen/seq-02/frame-000001.color.jpg"  # in the last scene
    good = image.read_bytes()
    truncated(image)
    line = one_line(run(*args, "--out", tmp_path / "d"))
    assert f"kitchen/seq-02 frame-000001: {image} is a damaged JPEG (Premature end of JPEG file)" in line
    assert "--skip-bad" in line
    assert sorted(p.name for p in (tmp_path / "d/frames").iterdir()) == ["frames-000000.tar", "frames-000001.tar"]
    assert "manifest.json: missing" in one_line(run("verify", tmp_path / "d"))  # nothing to take for data
    image.write_bytes(good)
    assert run(*args, "--out", tmp_path / "d").exit_code == 0
    assert tree_bytes(tmp_path / "d") == tree_bytes(tmp_path / "clean")
    truncated(image)
    result = run(*args, "--out", tmp_path / "e", "--skip-bad")
    assert result.exit_code == 0 and "skipped 1 frame(s) whose file does not decode, first: " in result.output
    assert "3 scene(s), 5 video(s), 14 frames" in result.output
    assert json.loads((tmp_path / "e/manifest.json").read_text())["sources"]["2"]["dropped"]["frames_bad"] == 1


def test_every_missing_file_is_counted_and_the_first_few_named_before_anything_is_written(exported, tmp_path):
    doc = json.loads((exported / "transforms.json").read_text())
    for i in (2, 3, 5, 6, 8):
        (exported / doc["frames"][i]["file_path"]).unlink()
    line = one_line(ingest_tj(exported, tmp_path / "d"))
    assert f"{exported}: 5 frame(s) lack a file (pass --skip-missing to skip them); first: " in line
    assert [f"frame {i} (" in line for i in (2, 3, 5, 6, 8)] == [True, True, True, False, False]
    assert not (tmp_path / "d").exists() or not any((tmp_path / "d").rglob("*.tar"))
    result = ingest_tj(exported, tmp_path / "e", "--skip-missing")
    assert result.exit_code == 0 and "skipped 5 frame(s) missing a file, first: " in result.output


def test_the_three_split_files_of_a_synthetic_scene_are_its_three_videos(exported, tmp_path):
    doc = json.loads((exported / "transforms.json").read_text())
    for name, part in (("train", doc["frames"][:6]), ("val", doc["frames"][6:9]), ("test", doc["frames"][9:])):
        (exported / f"transforms_{name}.json").write_text(json.dumps({**doc, "frames": part}))
    (exported / "transforms.json").unlink()
    result = ingest_tj(exported, tmp_path / "d")
    assert result.exit_code == 0 and "1 scene(s), 3 video(s), 12 frames" in result.output, result.output
    sources = json.loads((tmp_path / "d/manifest.json").read_text())["sources"]["0"]
    assert sources["videos"] == [f"tj/transforms_{n}.json" for n in ("train", "val", "test")]
    _, imported = records(tmp_path / "d")
    assert [(r["video"], r["t"]) for r in imported][5:8] == [(0, 5), (1, 0), (1, 1)]
    np.testing.assert_allclose(imported[6]["cam2world"], np.array(doc["frames"][6]["transform_matrix"]) @ np.diag(
        [1.0, -1.0, -1.0, 1.0]), atol=1e-12)


@pytest.mark.parametrize("key,value,says", [
    ("w", 128.5, "w must be a positive integer, got 128.5"),
    ("w", 10**400, "w must be an integer in [1, 65535], got 100000000000..."),
    ("fl_x", 1e308, "fl_x must be in (0, 1e+06], got 1e+308"),
    ("k1", 1e10, "k1 must be in [-10, 10], got 1e+10"),
    ("cx", "24", "cx must be a number, got '24'"),
])
def test_a_number_out_of_its_range_is_one_line_naming_the_frame_and_the_key(exported, tmp_path, key, value, says):
    edit_doc(exported, lambda doc: doc["frames"][0].__setitem__(key, value))  # json writes 10**400's 401 digits
    line = one_line(ingest_tj(exported, tmp_path / "d"))
    assert line.endswith(f"transforms.json frame 0 (images/s000001_v00_t0000.jpg): {says}"), line


def test_depth_scale_overrides_the_files_own_and_says_so(exported, tmp_path):
    result = ingest_tj(exported, tmp_path / "d", "--depth-scale", 0.002)
    assert result.exit_code == 0, result.output
    assert f"depth_scale 0.002 m per unit overrides {exported / 'transforms.json'}'s depth_unit_scale_factor 0.001" \
        in result.output
    rows, _ = records(tmp_path / "d")
    mm = cv2.imread(str(exported / json.loads((exported / "transforms.json").read_text())["frames"][0][
        "depth_file_path"]), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decode_png16(read_field(tmp_path / "d", rows[0], "depth")), mm.astype(np.int64) * 2)
    assert json.loads((tmp_path / "d/manifest.json").read_text())["generator"]["depth_scale"] == 0.002


def test_a_sensors_no_depth_value_is_dropped_counted_and_stored_as_none(tiny_dataset, tmp_path):
    src, _ = rgbd_folder(tiny_dataset, tmp_path / "seq")
    path = src / "frame-000002.depth.png"
    mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    mm[:3, :10] = 65535  # 7-Scenes' "no depth"; 65.535 m if taken at its word
    cv2.imwrite(str(path), mm)
    result = ingest_rgbd(src, tmp_path / "d")
    assert result.exit_code == 0 and "dropped 30 depth value(s) in 1 frame(s) that the source means as no depth " \
        "(--depth-invalid), stored as 0 = no depth" in result.output, result.output
    rows, _ = records(tmp_path / "d")
    np.testing.assert_array_equal(decode_png16(read_field(tmp_path / "d", rows[2], "depth")), np.where(mm == 65535, 0, mm))
    assert json.loads((tmp_path / "d/manifest.json").read_text())["sources"]["0"]["dropped"]["depth_invalid"] == 30


def test_per_frame_intrinsics_and_labels_with_the_scenes_classes(tiny_dataset, tmp_path):
    src, recs = rgbd_folder(tiny_dataset, tmp_path / "seq", frames=3)
    (src / "camera-intrinsics.txt").unlink()
    for i in range(3):
        K = np.array(recs[i]["K"])
        K[0, 0] += i  # each frame its own
        np.savetxt(src / f"frame-{i:06d}.intrinsics.txt", K)
        ids = np.zeros((48, 48), np.uint16)
        ids[10:20, 5:15], ids[30:, :] = 4, 1000 + i
        cv2.imwrite(str(src / f"frame-{i:06d}.inst.png"), ids)
    (src / "classes.json").write_text(json.dumps({"4": "Chair", "1000": "Floor", "1001": "Floor", "1002": "Floor"}))
    result = run("ingest", src, "--format", "rgbd-folder", "--out", tmp_path / "d")
    assert result.exit_code == 0, result.output
    rows, imported = records(tmp_path / "d")
    assert [r["K"][0][0] for r in imported] == [recs[i]["K"][0][0] + i for i in range(3)]
    assert imported[1]["instances"] == {"4": {"class_id": 1, "class_name": "Chair"},
                                        "1001": {"class_id": 2, "class_name": "Floor"}}
    assert json.loads((tmp_path / "d/manifest.json").read_text())["classes"] == {"1": "Chair", "2": "Floor"}
    assert (decode_png16(read_field(tmp_path / "d", rows[1], "inst")) == 1001).sum() == 18 * 48
    assert run("verify", tmp_path / "d", "--decode").exit_code == 0
    (src / "classes.json").write_text(json.dumps({"4": "Chair"}))
    assert "instance id 1000 of frame-000000.inst.png is not in its scene's classes.json" in one_line(
        run("ingest", src, "--format", "rgbd-folder", "--out", tmp_path / "e"))
    np.savetxt(tmp_path / "K.txt", np.array(recs[0]["K"]))
    line = one_line(run("ingest", src, "--format", "rgbd-folder", "--intrinsics", tmp_path / "K.txt", "--out",
                        tmp_path / "f"))
    assert "its frames have their own intrinsics files; leave out --intrinsics" in line


@pytest.mark.parametrize("option, formats", [(("--colmap-model", 1), "colmap"),
                                             (("--frame-order", "natural"), "llff or idr")])
def test_an_option_of_another_format_is_refused(tiny_dataset, tmp_path, option, formats):
    src, _ = rgbd_folder(tiny_dataset, tmp_path / "seq")
    line = one_line(ingest_rgbd(src, tmp_path / "d", *option))
    assert line.endswith(f"{option[0]} applies to --format {formats} only, not rgbd-folder")


def matched_by_position(fmt, root, names):
    """An idr or llff capture of small images named ``names``, camera i's image names[i]."""
    poses = fixtures.orbit_poses(len(names), centre=(0.3, -0.2, 1.1), radius=3.0, seed=5)
    if fmt == "idr":
        K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
        fixtures.write_idr(root, [K] * len(names), poses, fixtures.scale_matrix((0.3, -0.2, 1.1), 0.8), (32, 24),
                           names=names)
    else:
        fixtures.write_llff(root, poses, (24, 32, 29.0), [(1.0, 9.0)] * len(names), names, {"images": (32, 24)})
    return root


@pytest.mark.parametrize("fmt, folder, matched, tools", [
    ("idr", "image", "cameras_sphere.npz's world_mat_i are matched", "IDR's and NeuS's loaders"),
    ("llff", "images", "poses_bounds.npy's rows are matched", "LLFF's imgs2poses.py and NeRF's load_llff.py")],
    ids=["idr", "llff"])
def test_unpadded_names_matched_to_cameras_by_position_are_refused_without_frame_order(tmp_path, fmt, folder,
                                                                                        matched, tools):
    """DTU's scan24 renamed 0.png ... 48.png: cameras went to images in sorted order (10.png
    got world_mat_2), and verify --decode passed."""
    src = matched_by_position(fmt, tmp_path / "scan24", [f"{i}.png" for i in range(12)])
    line = one_line(run("ingest", src, "--format", fmt, "--out", tmp_path / "d"))
    assert line.endswith(f"{src}: {folder}/10.png comes before {folder}/2.png in sorted order but after it in natural "
                         f"order, and {matched} to the images by position; pass --frame-order natural (cameras "
                         "numbered by the number in the name, as the README recommends) or --frame-order sorted "
                         f"(as {tools} list them)")
    assert not (tmp_path / "d").exists()
    assert run("ingest", src, "--format", fmt, "--out", tmp_path / "d", "--frame-order", "natural").exit_code == 0


def test_frame_order_is_recorded_where_given_and_resumes_only_the_same(tmp_path):
    src = matched_by_position("idr", tmp_path / "scan", [f"{i:06d}.png" for i in range(12)])  # both orders agree

    def generator(out):
        return json.loads((out / "manifest.json").read_text())["generator"]

    assert run("ingest", src, "--format", "idr", "--out", tmp_path / "a").exit_code == 0
    assert "frame_order" not in generator(tmp_path / "a")  # a default run's manifest is what it was
    assert run("ingest", src, "--format", "idr", "--out", tmp_path / "b", "--frame-order", "natural").exit_code == 0
    assert generator(tmp_path / "b")["frame_order"] == "natural"
    frames = {name: data for name, data in tree_bytes(tmp_path / "a").items() if name.startswith("frames")}
    assert frames and frames == {n: d for n, d in tree_bytes(tmp_path / "b").items() if n.startswith("frames")}
    assert run("ingest", src, "--format", "idr", "--out", tmp_path / "b", "--frame-order", "natural").exit_code == 0
    line = one_line(run("ingest", src, "--format", "idr", "--out", tmp_path / "b", "--frame-order", "sorted"))
    assert "made with other arguments (differs in frame_order)" in line


def test_an_llff_capture_with_a_colmap_camera_is_undistorted_and_says_so_unless_no_undistort(tmp_path):
    """The statue's sparse/0/cameras.bin (SIMPLE_RADIAL k1 = -0.55) was ignored without a word."""
    src = matched_by_position("llff", tmp_path / "statue", [f"{i:02d}.png" for i in range(4)])
    fixtures.write_colmap_binary(src / "sparse/0", [fixtures.ColmapCamera(1, "SIMPLE_RADIAL", 32, 24,
                                                                          [29.0, 16.5, 11.5, -0.55])], [])
    result = run("ingest", src, "--format", "llff", "--out", tmp_path / "a")
    assert result.exit_code == 0, result.output
    assert "undistorted 4 image(s) to pinhole" in result.output
    assert ("the camera of sparse/0/cameras.bin (SIMPLE_RADIAL, params 29 16.5 11.5 -0.55) replaces "
            "poses_bounds.npy's: its distortion undone, its principal point for the image centre (cx 16.5, cy 11.5 "
            "at the images' size); pass --no-undistort to keep the images as they are") in result.output
    generator = json.loads((tmp_path / "a/manifest.json").read_text())["generator"]
    assert "undistort" not in generator  # recorded where given
    _, recs = records(tmp_path / "a")
    assert recs[0]["K"][0][2] == 16.5
    result = run("ingest", src, "--format", "llff", "--out", tmp_path / "b", "--no-undistort")
    assert result.exit_code == 0 and "undistorted" not in result.output and "replaces" not in result.output
    assert json.loads((tmp_path / "b/manifest.json").read_text())["generator"]["undistort"] is False
    assert records(tmp_path / "b")[1][0]["K"][0][2] == 16.0  # LLFF's: the centre
    line = one_line(run("ingest", src, "--format", "colmap", "--out", tmp_path / "c", "--no-undistort"))
    assert line.endswith("--no-undistort applies to --format llff only, not colmap")


def test_an_import_whose_depths_the_renderer_does_not_reach_is_told_the_scale_that_fits(tmp_path):
    """LLFF bounds of 1 to 9 against the renderer's 0.4 to 5.5: no word before."""
    src = matched_by_position("llff", tmp_path / "room", [f"{i:02d}.png" for i in range(4)])  # bounds 1 to 9
    result = run("ingest", src, "--format", "llff", "--out", tmp_path / "a")
    assert result.exit_code == 0, result.output
    assert ("nrc-data ingest: hint: depths of 1 to 9 (the sampled frames' near_far) lie outside the renderer's near "
            "0.4 to far 5.5 (nrc-model train's model.render near and far): --scale 0.49 brings them to 0.49 to "
            "4.41") in result.output
    result = run("ingest", src, "--format", "llff", "--out", tmp_path / "b", "--scale", 0.49)
    assert result.exit_code == 0 and "hint" not in result.output, result.output


def test_imported_scenes_keep_their_splits_when_a_scene_is_added_to_the_root(tiny_dataset, tmp_path):
    """Import 5 scenes, shard; import the same 5 and a 6th, shard: the 5 keep their splits."""
    rows, recs = records(tiny_dataset)
    splits = []
    for i, names in enumerate((["bath", "hall", "loft", "porch", "study"], ["attic", "bath", "hall", "loft", "porch",
                                                                          "study"])):
        for n, name in enumerate(names):
            if not (tmp_path / "root" / name).exists():
                rgbd_folder(tiny_dataset, tmp_path / "root" / name, n % 3, n % 2, frames=2)
        K = tmp_path / "root" / "bath" / "camera-intrinsics.txt"
        assert run("ingest", tmp_path / "root", "--format", "rgbd-folder", "--intrinsics", K,
                   "--out", tmp_path / f"d{i}").exit_code == 0
        result = run("shard", tmp_path / f"d{i}", "--out", tmp_path / f"p{i}", "--window", 2, "--seed", 4,
                     "--split", "train=0.6,test=0.4", "--no-progress")
        assert result.exit_code == 0, result.output
        frames = json.loads((tmp_path / f"d{i}/manifest.json").read_text())["sources"]
        pairs = json.loads((tmp_path / f"p{i}/manifest.json").read_text())["splits"]
        splits.append({frames[str(s)]["name"]: split for split, scenes in pairs.items() for s in scenes})
    assert set(splits[0].values()) == {"train", "test"} and len(splits[1]) == 6
    assert {name: split for name, split in splits[1].items() if name != "attic"} == splits[0]


@pytest.mark.parametrize("name", ["deep", "bigint"])
def test_a_transforms_json_nested_too_deeply_or_with_a_5000_digit_number_is_one_line_naming_it(exported, tmp_path,
                                                                                              name):
    text, reason = PATHOLOGICAL_JSON[name]
    (exported / "transforms.json").write_text(text)
    line = one_line(ingest_tj(exported, tmp_path / "d"))  # was a RecursionError traceback; a line naming no file
    assert f"{exported / 'transforms.json'}: not a readable transforms.json" in line and reason in line

"""nrc-data ingest --format colmap and export --format colmap as a user runs them."""

import json

import capture_writers as fixtures
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import read_field

from cli.data import main
from nrc_data.contract.codecs import decode_png16


def run(*args):
    quiet = ["--no-progress"] if args[0] == "ingest" else []  # the bar's lines would mix with the output
    return CliRunner().invoke(main, [str(a) for a in args] + quiet)


def test_ingest_of_a_scene_split_into_several_models_reads_the_largest_and_says_which(tmp_path):
    cameras, images, _ = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path / "garden", cameras, images, model_dir="sparse/1", text=False)
    fixtures.write_colmap_binary(tmp_path / "garden/sparse/0", cameras, images[:2])
    result = run("ingest", tmp_path / "garden", "--format", "colmap", "--out", tmp_path / "a", "--resize", "32x24")
    assert result.exit_code == 0, result.output
    assert ("read sparse/1 (6 images), the largest of 2 models (sparse/0: 2); --colmap-model N reads sparse/N"
            in result.output)
    assert result.output.strip().endswith("1 scene(s), 1 video(s), 6 frames")
    result = run("ingest", tmp_path / "garden", "--format", "colmap", "--out", tmp_path / "b", "--resize", "32x24",
                 "--colmap-model", "0")
    assert result.exit_code == 0 and "largest" not in result.output
    assert result.output.strip().endswith("1 scene(s), 1 video(s), 2 frames")


def test_ingest_of_a_rig_capture_is_one_video_posed_by_its_frames_and_says_so(tmp_path):
    fixtures.colmap_rig_capture(tmp_path / "rig", binary=True)
    result = run("ingest", tmp_path / "rig", "--format", "colmap", "--out", tmp_path / "a")
    assert result.exit_code == 0, result.output
    assert ("posed by their frames' rig poses and their cameras' in the rig: rig 1 of cameras 1, 2 (3 frames); "
            "rig 2 of cameras 3, 4 (3 frames); one video, its images in name order") in result.output
    assert result.output.strip().endswith("1 scene(s), 1 video(s), 12 frames")


# --- export --format colmap -----------------------------------------------------------------

def scene_records(data, scene):
    """{key: record} of a scene's frames, read as stored."""
    rows = pq.read_table(data / "frames.parquet").to_pylist()
    return {r["key"]: json.loads(read_field(data, r, "json")) for r in rows if r["scene"] == scene}


def export_scene_1(tiny_dataset, out):
    result = run("export", tiny_dataset, "--format", "colmap", "--out", out, "--scene", 1)
    assert result.exit_code == 0, result.output
    assert result.output.strip() == f"wrote {out / 'sparse' / '0'}"
    return out


@pytest.fixture(scope="module")
def colmap_export(tiny_dataset, tmp_path_factory):
    """Scene 1 of the tiny dataset (two videos) exported as a COLMAP project (read-only)."""
    return export_scene_1(tiny_dataset, tmp_path_factory.mktemp("colmap") / "cm")


@pytest.mark.parametrize("fmt", ["binary", "text"])
def test_a_colmap_export_imports_back_with_the_same_poses_and_cameras(tiny_dataset, colmap_export, fmt):
    """Round trip through the COLMAP importer: every frame of both videos, to 1e-9."""
    from nrc_data.sources.formats.colmap import read_colmap

    records = scene_records(tiny_dataset, 1)
    model = read_colmap(colmap_export, fmt=fmt)
    assert sorted(v.name for v in model.views) == sorted(f"{key}.jpg" for key in records) and model.missing == []
    assert {r["video"] for r in records.values()} == {0, 1}
    for view in model.views:
        record = records[view.name.split(".")[0]]
        np.testing.assert_allclose(view.cam2world, record["cam2world"], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(view.K, record["K"])
        assert (view.width, view.height) == (record["width"], record["height"]) and view.distortion is None
        assert view.image.read_bytes() == read_field(tiny_dataset, row_of(tiny_dataset, record), "rgb")


def row_of(data, record):
    rows = pq.read_table(data / "frames.parquet").to_pylist()
    return next(r for r in rows if (r["scene"], r["video"], r["t"]) == (record["scene"], record["video"], record["t"]))


@pytest.mark.parametrize("fmt", ["binary", "text"])
def test_pycolmap_reads_a_colmap_export_with_our_poses_and_points_where_the_depth_puts_them(tiny_dataset,
                                                                                          colmap_export, fmt):
    """COLMAP's own reader (pycolmap) as the reference: the cameras, each image's world-to-camera
    (COLMAP's convention, X_c = R X_w + t), and every point projecting onto the pixel centre that
    observes it, at the depth the frame's depth map holds there."""
    import pycolmap

    reconstruction = pycolmap.Reconstruction()
    folder = str(colmap_export / "sparse" / "0")
    reconstruction.read_binary(folder) if fmt == "binary" else reconstruction.read_text(folder)
    records = scene_records(tiny_dataset, 1)
    assert reconstruction.num_reg_images() == len(records) == 24
    for image in reconstruction.images.values():
        record = records[image.name.split(".")[0]]
        world2cam = np.linalg.inv(np.array(record["cam2world"]))
        np.testing.assert_allclose(image.cam_from_world().matrix(), world2cam[:3], rtol=0, atol=1e-9)
        camera = reconstruction.cameras[image.camera_id]
        assert camera.model.name == "PINHOLE" and (camera.width, camera.height) == (record["width"], record["height"])
        np.testing.assert_array_equal(camera.calibration_matrix(), record["K"])
    assert 1000 < reconstruction.num_points3D() <= 100_000
    depth = {}
    for point_id in sorted(reconstruction.point3D_ids())[::97]:  # some 500 of them, from every frame
        point = reconstruction.points3D[point_id]
        (element,) = point.track.elements
        image = reconstruction.images[element.image_id]
        observed = image.points2D[element.point2D_idx]
        assert observed.point3D_id == point_id
        Xc = image.cam_from_world() * point.xyz
        np.testing.assert_allclose(reconstruction.cameras[image.camera_id].img_from_cam(Xc), observed.xy, atol=1e-6)
        key = image.name.split(".")[0]
        if key not in depth:
            depth[key] = decode_png16(read_field(tiny_dataset, row_of(tiny_dataset, records[key]), "depth")) * 1e-3
        u, v = (observed.xy - 0.5).astype(int)
        assert Xc[2] == pytest.approx(depth[key][v, u], abs=1e-9)


def test_a_colmap_export_of_one_video_over_an_older_export_replaces_it_whole(tiny_dataset, tmp_path):
    from nrc_data.sources.formats.colmap import read_colmap

    out = export_scene_1(tiny_dataset, tmp_path / "cm")
    before = sorted(p.name for p in (out / "images").iterdir())
    result = run("export", tiny_dataset, "--format", "colmap", "--out", out, "--scene", 2, "--video", 1)
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in (out / "images").iterdir())
    assert names == sorted(v.name for v in read_colmap(out).views) and len(names) == 12
    assert all(name.startswith("s000002_v01_") for name in names) and not set(names) & set(before)
    assert sorted(p.name for p in (out / "depth").iterdir()) == [n.replace(".jpg", ".png") for n in names]


@pytest.mark.parametrize("args, message", [
    ([], "pick a scene with --scene (it holds scenes [[0, 3]])"), (["--scene", 9], "no scene 9; it holds scenes [[0, 3]]"),
    (["--scene", 1, "--video", 7], "scene 1 has no video 7; its videos are [0, 1]"),
])
def test_a_colmap_export_of_a_scene_or_video_that_does_not_exist_lists_what_does(tiny_dataset, tmp_path, args,
                                                                                 message):
    result = run("export", tiny_dataset, "--format", "colmap", "--out", tmp_path / "x", *args)
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and message in lines[0], result.output


def test_a_colmap_capture_imported_and_exported_back_has_its_poses_and_no_points_without_depth(tmp_path):
    """COLMAP to frames to COLMAP: the frames' (undistorted, resized) cameras and the source's
    poses, and an empty points3D, as pycolmap reads it."""
    import pycolmap

    cameras, images, poses = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path / "garden", cameras, images)
    assert run("ingest", tmp_path / "garden", "--format", "colmap", "--out", tmp_path / "d",
               "--resize", "32x24").exit_code == 0
    result = run("export", tmp_path / "d", "--format", "colmap", "--out", tmp_path / "cm")
    assert result.exit_code == 0, result.output
    assert not (tmp_path / "cm" / "depth").exists()
    reconstruction = pycolmap.Reconstruction(str(tmp_path / "cm" / "sparse" / "0"))
    assert reconstruction.num_points3D() == 0 and reconstruction.num_reg_images() == 6
    records = scene_records(tmp_path / "d", 0)
    truth = {im.name: pose for im, pose in zip(images, poses)}
    for image in reconstruction.images.values():
        record = records[image.name.split(".")[0]]
        cam2world = np.linalg.inv(np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]))
        np.testing.assert_allclose(cam2world, truth[record["source"]], atol=1e-9)
        np.testing.assert_allclose(reconstruction.cameras[image.camera_id].calibration_matrix(), record["K"], atol=0)
        assert len(image.points2D) == 0


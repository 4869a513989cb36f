"""--format nyu: a small nyu_depth_v2_labeled.mat written with h5py in the official layout
(MATLAB's arrays transposed, strings behind references), imported and read back; splits.mat's
test images; class maps; wrong files refused in one line."""

import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import refused_while_another_runs, start_paused_run, tree_bytes
from nyu_files import H, NAMES, SCENES, W, nyu_arrays, toolbox_instances, write_labeled
from scipy.io import savemat

from cli.data import main
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.sources.formats import ingest
from nrc_data.sources.formats.nyu import FX, FY, CX, CY, image_number
from nrc_data.sources.imports import IngestError, IngestOptions

PROGRESS = "cli.common:ProgressBar.__call__"  # its 2nd call: a run has its first scene's result

@pytest.fixture
def labeled(tmp_path):
    arrays = nyu_arrays()
    return write_labeled(tmp_path / "nyu_depth_v2_labeled.mat", arrays), arrays


def frames_by_number(out):
    manifest = load_manifest(out)
    with FrameReader(out) as reader:
        return {image_number(f.record["source"]): f for f in
                (reader.frame(row) for row in load_index(out, manifest).to_pylist())}, manifest


def test_every_image_is_a_frame_without_a_pose_its_pixels_depth_and_instances_the_files(labeled, tmp_path):
    path, arrays = labeled
    manifest, report = ingest("nyu", path, tmp_path / "out")
    frames, _ = frames_by_number(tmp_path / "out")
    assert sorted(frames) == [1, 2, 3, 4, 5] and manifest["schema_version"] == 3
    assert manifest["counts"] == {"scenes": 2, "videos": 2, "frames": 5, "unposed": 5}
    assert [s["name"] for s in manifest["sources"].values()] == ["kitchen_0004", "office_0001"]
    assert manifest["classes"] == {str(i + 1): name for i, name in enumerate(NAMES)}
    for n, frame in frames.items():
        i = n - 1
        assert frame.record["posed"] is False and frame.record["scene"] == (0 if SCENES[i] == "kitchen_0004" else 1)
        assert np.abs(frame.rgb.astype(int) - arrays["images"][i]).mean() < 4  # JPEG, q95 (a flipped read: ~60)
        np.testing.assert_allclose(frame.depth, arrays["depths"][i], atol=1e-6)
        ids, labels_of = toolbox_instances(arrays["labels"][i], arrays["instances"][i])
        np.testing.assert_array_equal(frame.inst, ids)
        assert frame.record["instances"] == {str(k + 1): {"class_id": label, "class_name": NAMES[label - 1]}
                                             for k, label in enumerate(labels_of)}
        K = np.array(frame.record["K"])  # NYU's camera on this grid, its 1-based principal point made 0.5-based
        np.testing.assert_allclose(K, [[FX * W / 640, 0, (CX - 0.5) * W / 640], [0, FY * H / 480, (CY - 0.5) * H / 480],
                                       [0, 0, 1]])
    assert frames[1].key == "s000000_v00_t0000" and frames[4].key == "s000000_v00_t0002"  # a scene's images in order
    assert any("have no pose" in line for line in report.lines())


def test_splits_mat_keeps_the_test_images_alone(labeled, tmp_path):
    path, _ = labeled
    savemat(tmp_path / "splits.mat", {"testNdxs": np.array([[2.0], [5.0]]), "trainNdxs": np.array([[1.0], [3.0], [4.0]])})
    ingest("nyu", path, tmp_path / "out", IngestOptions(splits=tmp_path / "splits.mat"))
    frames, manifest = frames_by_number(tmp_path / "out")
    assert sorted(frames) == [2, 5] and manifest["counts"]["frames"] == 2
    savemat(tmp_path / "far.mat", {"testNdxs": np.array([[9.0]])})
    with pytest.raises(IngestError, match="testNdxs names image 9, .* holds 5"):
        ingest("nyu", path, tmp_path / "out2", IngestOptions(splits=tmp_path / "far.mat"))


def test_a_class_map_groups_the_names(labeled, tmp_path):
    path, arrays = labeled
    (tmp_path / "thor.json").write_text(json.dumps({"chair": "Chair", "table": "DiningTable"}))
    ingest("nyu", path, tmp_path / "json", IngestOptions(class_map=tmp_path / "thor.json"))
    assert load_manifest(tmp_path / "json")["classes"] == {"1": "Chair", "2": "DiningTable", "3": "bed", "4": "floor",
                                                           "5": "wall"}
    cells = lambda names: np.array([[np.array(n)] for n in names], dtype=object).T  # a MATLAB 1 x n cell
    savemat(tmp_path / "classMapping40.mat", {"allClassName": cells(NAMES + ["sofa"]), "className": cells(["wall", "floor",
                                              "furniture"]), "mapClass": np.array([[1, 2, 3, 3, 3, 3]])})
    ingest("nyu", path, tmp_path / "mat", IngestOptions(class_map=tmp_path / "classMapping40.mat"))
    frames, manifest = frames_by_number(tmp_path / "mat")
    assert manifest["classes"] == {"1": "wall", "2": "floor", "3": "furniture"}
    ids, labels_of = toolbox_instances(arrays["labels"][0], arrays["instances"][0])
    assert [v["class_name"] for v in frames[1].record["instances"].values()] == \
        [["wall", "floor", "furniture", "furniture", "furniture"][label - 1] for label in labels_of]


def test_wrong_files_are_refused_in_one_line(labeled, tmp_path):
    path, arrays = labeled
    (tmp_path / "v5.mat").write_bytes(b"MATLAB 5.0 MAT-file" + bytes(200))
    write_labeled(tmp_path / "noinst.mat", arrays, skip=("instances",))
    with h5py.File(write_labeled(tmp_path / "python.mat", arrays), "r+") as f:  # images as Python holds them
        del f["images"]
        f["images"] = arrays["images"]
    write_labeled(tmp_path / "shape.mat", {**arrays, "depths": arrays["depths"][:, :, :-1]})
    write_labeled(tmp_path / "names.mat", arrays, names=NAMES[:4])
    savemat(tmp_path / "splits.mat", {"trainNdxs": np.array([[1.0]])})
    cases = [
        (["--format", "nyu", tmp_path / "v5.mat"], "v5.mat: not an HDF5 file (MATLAB v7.3)"),
        (["--format", "nyu", tmp_path / "noinst.mat"], "noinst.mat: no dataset instances"),
        (["--format", "nyu", tmp_path / "python.mat"], "python.mat: images is uint8 (5, 12, 16, 3), expected uint8 "
                                                        "(N, 3, W, H)"),
        (["--format", "nyu", tmp_path / "shape.mat"], "shape.mat: depths is (5, 15, 12), expected (N, W, H) = (5, 16, 12)"),
        (["--format", "nyu", tmp_path / "names.mat"], "names.mat: image 1: label 5 past the file's 4 names"),
        (["--format", "nyu", path, "--splits", tmp_path / "splits.mat"], "splits.mat: no testNdxs"),
        (["--format", "nyu", path, "--class-map", tmp_path / "v5.mat"], "v5.mat: not a class map"),
        (["--format", "colmap", path, "--splits", tmp_path / "splits.mat"], "--splits applies to --format nyu only"),
    ]
    for i, (args, message) in enumerate(cases):
        result = CliRunner().invoke(main, ["ingest", *map(str, args), "--out", str(tmp_path / f"o{i}"), "--no-progress"])
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1, result.output


def test_an_nyu_import_refuses_a_second_run_and_resumes_after_a_kill_to_the_same_bytes(labeled, tmp_path):
    path, _ = labeled
    args = ["ingest", path, "--format", "nyu", "--no-progress"]
    invoke = lambda *a: CliRunner().invoke(main, [str(x) for x in a])  # noqa: E731
    assert invoke(*args, "--out", tmp_path / "ref").exit_code == 0
    out = tmp_path / "d"
    line = refused_while_another_runs(invoke, PROGRESS, tmp_path / "gate", [*args, "--out", out],
                                      [*args, "--out", out])
    assert str(out) in line and "in use by another run" in line
    assert tree_bytes(out) == tree_bytes(tmp_path / "ref")  # the first run, let go, finished whole
    killed = tmp_path / "k"
    proc = start_paused_run(PROGRESS, tmp_path / "never", *args, "--out", killed, calls=2)
    proc.kill()
    proc.communicate(timeout=60)
    assert not (killed / "manifest.json").exists() and list((killed / "frames").glob("frames-*.tar"))  # mid-run
    assert invoke(*args, "--out", killed).exit_code == 0  # the same command again
    assert tree_bytes(killed) == tree_bytes(tmp_path / "ref")

"""nrc-model segment, depth-order and codebook on an NYU Depth v2 import (frames without a pose):
class-level scores, NYU's test images by --split-from splits.mat, scores against scikit-learn."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import write_frames
from nyu_files import nyu_arrays, write_labeled
from scipy.io import savemat
from sklearn.metrics import adjusted_rand_score

from cli.model import main
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.geometry.camera import pose_from_heading
from nrc_data.run.fileio import sha256_file
from nrc_data.sources.formats import ingest
from nrc_model.eval.protocol import class_map

TEST_IMAGES = [2, 3, 5]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def nyu(tmp_path_factory):
    """(an import of every image of a 5-image file at 48 x 36, splits.mat naming 3 test images)."""
    root = tmp_path_factory.mktemp("nyu")
    path = write_labeled(root / "nyu_depth_v2_labeled.mat", nyu_arrays(size=(36, 48)))
    ingest("nyu", path, root / "frames")
    savemat(root / "splits.mat", {"testNdxs": np.array(TEST_IMAGES, float)[:, None],
                                  "trainNdxs": np.array([[1.0], [4.0]])})
    return root / "frames", root / "splits.mat"


def frames_of(root):
    with FrameReader(root) as reader:
        return {f.key: f for f in (reader.frame(r) for r in load_index(root, load_manifest(root)).to_pylist())}


def test_segment_scores_nyus_test_images_at_class_and_instance_level_as_scikit_learn_does(tiny_checkpoint, nyu, tmp_path):
    frames, splits = nyu
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", frames, "--split-from", splits,
                 "--protocol", "all", "--out", tmp_path / "seg", "--no-progress")
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "seg/metrics.json").read_text())
    by_key = frames_of(frames)
    picked = sorted(r["key"] for r in metrics["per_frame"])
    assert picked == sorted(k for k, f in by_key.items() if int(f.record["source"].split("#")[1]) in TEST_IMAGES)
    assert metrics["identity"]["split_from_sha256"] == sha256_file(splits) and metrics["identity"]["split"] == "test"
    for r in metrics["per_frame"]:
        frame = by_key[r["key"]]
        codes = cv2.imread(str(tmp_path / f"seg/masks/{r['key']}.png"), cv2.IMREAD_UNCHANGED)
        scored = frame.inst > 0
        assert r["ari_class"] == pytest.approx(adjusted_rand_score(class_map(frame)[scored], codes[scored]))
        assert r["ari_instance"] == pytest.approx(adjusted_rand_score(frame.inst[scored], codes[scored]))
        fg = scored & ~np.isin(class_map(frame), [1, 2])  # NYU's wall and floor (labels 1, 2) are background
        assert r["fg_ari_class"] == pytest.approx(adjusted_rand_score(class_map(frame)[fg], codes[fg]))
    names = {row["class_name"] for row in json.loads((tmp_path / "seg/classes.json").read_text())["classes"]}
    assert names == {"wall", "floor", "chair", "table", "bed"}


def test_depth_order_and_codebook_read_nyus_test_images(tiny_checkpoint, nyu, tmp_path):
    frames, splits = nyu
    result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", frames, "--split-from", splits,
                 "--protocol", "all", "--stride", 8, "--out", tmp_path / "do.json", "--no-progress")
    assert result.exit_code == 0, result.output
    out = json.loads((tmp_path / "do.json").read_text())
    assert out["frames"] == out["scored_frames"] == len(TEST_IMAGES) and out["n_pairs"] > 0
    result = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", frames, "--split-from", splits,
                 "--split", "train", "--out", tmp_path / "codebook.png", "--no-progress")
    assert result.exit_code == 0, result.output
    assert cv2.imread(str(tmp_path / "codebook.png")) is not None


def test_splits_mat_selects_an_nyu_imports_images_alone_and_says_so_in_one_line(tiny_checkpoint, nyu, tmp_path):
    frames, splits = nyu
    posed = write_frames(tmp_path / "posed", [pose_from_heading([0, 1.5, 0], 0.0)] * 2)
    cases = [(posed, "test", f"{splits}: a file selects the images of an nrc-data ingest --format nyu import; "
                             f"{posed} is of 'test'"),
             (frames, "val", f"{splits}: no split 'val' (splits.mat holds test and train)")]
    for data, split, message in cases:
        result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", data, "--split-from", splits,
                     "--split", split, "--out", tmp_path / "seg", "--no-progress")
        assert result.exit_code == 2 and message in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1


def test_the_paper_protocol_on_nyus_own_names_says_why_it_scores_nothing(tiny_checkpoint, nyu, tmp_path):
    frames, splits = nyu
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", frames, "--split-from", splits,
                 "--protocol", "paper", "--out", tmp_path / "seg", "--no-progress")
    assert result.exit_code == 0, result.output
    assert len(result.output.strip().splitlines()) == 1
    assert ("nothing scored (no pixel is of the paper's 21 THOR categories (the frames' classes: bed, chair, floor, "
            "table, wall); --protocol all scores") in result.output
    result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", frames, "--split-from", splits,
                 "--protocol", "paper", "--stride", 8, "--out", tmp_path / "do.json", "--no-progress")
    assert result.exit_code == 0, result.output
    assert result.output.strip().splitlines() == [
        "depth order, protocol paper: nothing scored (no pixel is of the paper's 21 THOR categories (the frames' "
        "classes: bed, chair, floor, table, wall); --protocol all scores every pixel with an instance, or an import's "
        "class map can name its classes as THOR does)"]  # was: a table of dashes
    assert json.loads((tmp_path / "do.json").read_text())["accuracy"] is None

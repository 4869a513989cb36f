"""nrc-model segment on mask-only frames (one foreground instance each, as a DTU import's):
foreground/background scores, checked against scikit-learn, instead of an ARI over one instance;
--protocol paper says in one line why it scores nothing."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from sklearn.metrics import adjusted_rand_score, jaccard_score

from cli.model import main
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore
from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading
from nrc_model.eval.report import segment_table
from nrc_model.eval.results import read_segment


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def masked(tmp_path_factory):
    """4 frames of 48 x 48: a bright disc on a dark ground, the disc instance 1 of class
    Foreground (an IDR mask's), depth 2 m."""
    root = tmp_path_factory.mktemp("masked") / "data"
    store = FrameStore(root)
    store.claim({"backend": "test", "seed": 0})
    v, u = np.mgrid[0:48, 0:48]
    frames = []
    for t in range(4):
        disc = (u - 20 - 2 * t) ** 2 + (v - 24) ** 2 < (10 + t) ** 2
        rgb = np.where(disc[..., None], 220, 30).astype(np.uint8).repeat(3, 2)
        record = frame_record(0, 0, t, "Imported", intrinsics_from_fov(48, 48, 60.0),
                              pose_from_heading([0.1 * t, 1.5, 0.0], 3.0 * t), 48, 48,
                              {"1": {"class_id": 1, "class_name": "Foreground"}})
        frames.append(Frame(record, {"rgb": rgb, "depth": np.full((48, 48), 2.0, np.float32),
                                     "inst": disc.astype(np.uint16)}))
    store.write_shard(0, frames, 95)
    store.finalize({"1": "Foreground"})
    return root


def test_mask_only_frames_are_scored_foreground_against_background_as_scikit_learn_does(tiny_checkpoint, masked, tmp_path):
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", masked, "--protocol", "all",
                 "--out", tmp_path / "seg", "--no-progress")
    assert result.exit_code == 0, result.output
    assert "mask-only frames (one instance each): foreground against background" in result.output
    assert result.output.splitlines()[1].split()[:4] == ["method", "FG", "IoU", "BG"]
    metrics = read_segment(tmp_path / "seg")
    assert metrics["truth"] == "mask" and metrics["ari"] is None and metrics["ari_instance"] is None
    with FrameReader(masked) as reader:
        truth = {r["key"]: reader.frame(r).inst > 0 for r in load_index(masked, load_manifest(masked)).to_pylist()}
    for r in metrics["per_frame"]:
        fg, codes = truth[r["key"]], cv2.imread(str(tmp_path / f"seg/masks/{r['key']}.png"), cv2.IMREAD_UNCHANGED)
        best = lambda region: max(jaccard_score(region.ravel(), (codes == c).ravel()) for c in np.unique(codes))
        assert r["fg_iou"] == pytest.approx(best(fg)) and r["bg_iou"] == pytest.approx(best(~fg))
        assert r["ari_fg_bg"] == pytest.approx(adjusted_rand_score(fg.ravel(), codes.ravel()))
        assert set(r) == {"key", "fg_iou", "bg_iou", "ari_fg_bg"}  # no ARI over one instance
    for scores in [metrics, *metrics["baselines"].values()]:
        assert 0 <= scores["fg_iou"] <= 1 and 0 <= scores["bg_iou"] <= 1
        assert scores["code_purity_fg"] is None  # one class in the foreground: purity 1.0 for any labeling
    # colour alone separates a bright disc from a dark ground: k-means on colour finds most of it (in one of
    # its k clusters), random labels a k-th of it
    k = metrics["active_codes"]
    assert metrics["baselines"]["kmeans_rgb"]["fg_iou"] > 0.5 > 2 / k > metrics["baselines"]["random"]["fg_iou"]
    assert "FG IoU" in segment_table(metrics)


def test_the_paper_protocol_on_mask_only_frames_says_why_it_scores_nothing(tiny_checkpoint, masked, tmp_path):
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", masked, "--protocol", "paper",
                 "--out", tmp_path / "seg", "--no-progress")  # was: a table of dashes
    assert result.exit_code == 0, result.output
    assert result.output.strip().splitlines() == [
        "4 frames, protocol paper, {} active codes: nothing scored (no pixel is of the paper's 21 THOR categories (the "
        "frames' classes: Foreground); --protocol all scores every pixel with an instance, or an import's class map can "
        "name its classes as THOR does); wrote {}/masks/, vis/ and categories.png, unscored".format(
            json.loads((tmp_path / "seg/metrics.json").read_text())["active_codes"], tmp_path / "seg")]
    assert read_segment(tmp_path / "seg")["nothing_scored"].startswith("no pixel is of the paper's 21 THOR categories")


def test_depth_order_on_mask_only_frames_says_there_is_no_pair_to_order(tiny_checkpoint, masked, tmp_path):
    result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", masked, "--protocol", "all",
                 "--stride", 8, "--out", tmp_path / "do.json", "--no-progress")
    assert result.exit_code == 0, result.output
    assert result.output.strip().splitlines() == [
        "depth order, protocol all: nothing scored (no frame holds two objects (not walls, floors or ceilings; 20 "
        "pixels or more) at different depths)"]

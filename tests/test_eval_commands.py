"""Evaluation: protocols on hand-made frames with known answers, the commands end to end."""

import json
import shutil

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner
from conftest import write_frames

from cli.model import main
from nrc_data.contract.records import Frame
from nrc_data.geometry.camera import pose_from_heading
from nrc_model.eval.depth_order import object_depths
from nrc_model.eval.protocol import frame_truth, protocol_masks
from nrc_model.eval.segment import score_frame

CLASSES = {"1": {"class_id": 1, "class_name": "Wall"}, "2": {"class_id": 2, "class_name": "Floor"},
           "3": {"class_id": 5, "class_name": "Sofa"}, "4": {"class_id": 4, "class_name": "Bed"}}


def hand_made():
    """A 4x8 frame: wall, floor, sofa and bed in vertical bands at depths 1, 2, 3, 4 m."""
    inst = np.repeat(np.array([[1, 1, 2, 2, 3, 3, 4, 4]], np.uint16), 4, 0)
    depth = inst.astype(np.float32)
    return Frame(np.zeros((4, 8, 3), np.uint8), depth, inst, {"instances": CLASSES}, "k")


def test_the_paper_protocol_keeps_its_categories_and_fg_drops_structure():
    frame = hand_made()
    evaluated, fg = protocol_masks(frame, "paper")
    assert set(np.unique(frame.inst[evaluated])) == {2, 4}  # Floor and Bed; not Wall or Sofa
    assert set(np.unique(frame.inst[fg])) == {4}
    evaluated, fg = protocol_masks(frame, "all")
    assert set(np.unique(frame.inst[evaluated])) == {1, 2, 3, 4} and set(np.unique(frame.inst[fg])) == {3, 4}
    with pytest.raises(ValueError, match="--protocol"):
        protocol_masks(frame, "coco")


def test_scores_of_known_labelings():
    frame = hand_made()
    truth = frame_truth(frame, "all")
    assert set(score_frame(truth, frame.inst.astype(np.int64)).values()) == {1.0}
    one = np.zeros_like(frame.inst, dtype=np.int64)
    s = score_frame(truth, one)
    assert s["ari"] == 0.0 and s["fg_ari"] == 0.0  # one segment for several objects: chance level


def test_object_depths_follow_the_best_overlapping_segment():
    frame = hand_made()
    segments = np.repeat(np.array([[0, 0, 0, 0, 1, 1, 2, 2]]), 4, 0)  # wall+floor merged
    pred = np.repeat(np.array([[5, 5, 5, 5, 9, 9, 7, 7]], np.float32), 4, 0)
    got = object_depths(frame, segments, pred, "all", min_pixels=1)
    assert got == [(3.0, 9.0), (4.0, 7.0)]  # the sofa and the bed; walls and floors are not objects


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_segment_writes_masks_at_image_size_vis_and_metrics(tiny_checkpoint, tiny_dataset, tiny_pairs, tmp_path):
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--split-from", tiny_pairs,
                 "--split", "test", "--protocol", "all", "--out", tmp_path / "seg", "--no-progress")
    assert result.exit_code == 0, result.output
    assert "kmeans_rgb" in result.output and "FG-ARI" in result.output
    metrics = json.loads((tmp_path / "seg/metrics.json").read_text())
    test_scenes = json.loads((tiny_pairs / "manifest.json").read_text())["splits"]["test"]
    assert metrics["frames"] == 24 * len(test_scenes) == len(metrics["per_frame"])
    assert all(r["key"][1:7] == f"{test_scenes[0]:06d}" for r in metrics["per_frame"])
    assert set(metrics["baselines"]) == {"kmeans_global_rgb", "kmeans_rgb", "kmeans_rgb_xy", "random"}
    assert -1 <= metrics["ari"] <= 1 and metrics["protocol"] == "all"
    key = metrics["per_frame"][0]["key"]
    mask = cv2.imread(str(tmp_path / f"seg/masks/{key}.png"), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (48, 48) and mask.dtype == np.uint16
    assert cv2.imread(str(tmp_path / f"seg/vis/{key}.png")).shape == (48, 144, 3)


SEGMENT_SCORES = ("ari", "fg_ari", "ari_instance", "fg_ari_instance", "ari_class", "fg_ari_class")
POOLED_SCORES = ("category_nmi", "category_nmi_fg", "code_purity_fg")


def test_segment_scores_every_method_at_both_levels_and_across_frames(tiny_checkpoint, tiny_dataset, tmp_path):
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 8,
                 "--protocol", "all", "--out", tmp_path / "seg", "--no-progress", "--verbose")
    assert result.exit_code == 0, result.output
    for column in ("ARI class", "FG class", "NMI fg", "purity fg", "kmeans_global_rgb", "kmeans_rgb *", "its code"):
        assert column in result.output
    metrics = json.loads((tmp_path / "seg/metrics.json").read_text())
    for scores in [metrics, *metrics["baselines"].values()]:
        for r in scores["per_frame"]:
            assert r["ari"] == max(r["ari_instance"], r["ari_class"])
            if r["fg_ari"] is not None:  # None: no foreground in the frame
                assert r["fg_ari"] == max(r["fg_ari_instance"], r["fg_ari_class"])
        assert all(0 <= scores[name] <= 1 for name in POOLED_SCORES)
        assert scores["ari"] == pytest.approx(np.mean([r["ari"] for r in scores["per_frame"]]))
    assert metrics["shared_labels"] and metrics["baselines"]["kmeans_global_rgb"]["shared_labels"]
    assert not metrics["baselines"]["kmeans_rgb"]["shared_labels"]
    assert metrics["global_kmeans"]["clusters"] == metrics["active_codes"]
    classes = json.loads((tmp_path / "seg/classes.json").read_text())
    rows = classes["classes"]
    assert sum(r["pixels"] for r in rows) == sum(c["pixels"] for c in classes["codes"])
    assert sum(r["share"] for r in rows) == pytest.approx(1.0)
    assert all(0 < r["code_share_of_class"] <= 1 and 0 < r["code_purity"] <= 1 for r in rows)
    assert rows[0]["class_name"] in result.output
    sheet = cv2.imread(str(tmp_path / "seg/categories.png"))
    assert sheet.shape[0] >= 52 * min(16, len(classes["codes"]))


def test_segment_names_the_shard_and_frame_of_a_damaged_png(tiny_checkpoint, tiny_dataset, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    row = pq.read_table(data / "frames.parquet").to_pylist()[0]
    with open(data / row["shard"], "r+b") as f:  # a flipped byte in the instance PNG: its CRC no longer holds
        f.seek(row["inst_offset"] + row["inst_size"] // 2)
        byte = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([byte[0] ^ 0xFF]))
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", data, "--max-frames", 1,
                 "--out", tmp_path / "seg", "--no-progress")
    assert result.exit_code == 2, result.output
    assert str(data / row["shard"]) in result.output and row["key"] in result.output and "inst" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_depth_order_reports_nrc_and_a_baseline(tiny_checkpoint, tiny_dataset, tmp_path):
    result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 6,
                 "--pairs", 50, "--protocol", "all", "--out", tmp_path / "do.json", "--no-progress")
    assert result.exit_code == 0, result.output
    out = json.loads((tmp_path / "do.json").read_text())
    assert 0 < out["n_pairs"] <= 50 and 0 <= out["accuracy"] <= 1
    assert out["baseline"]["n_pairs"] > 0


def test_bad_inputs_get_one_line_errors(tiny_checkpoint, tiny_dataset, tiny_pairs, tmp_path):
    no_depth = write_frames(tmp_path / "nodepth", [pose_from_heading([0, 1.5, 0], 0.0)] * 3, depth=False)
    result = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", no_depth, "--out", tmp_path / "x.json")
    assert result.exit_code == 2 and "needs depth maps" in result.output
    state = torch.load(tiny_checkpoint, weights_only=False)
    state["model_config"]["encoder"]["groups"] = 4  # a config this code does not know
    torch.save(state, tmp_path / "other.pt")
    result = run("segment", "--checkpoint", tmp_path / "other.pt", "--frames", tiny_dataset, "--out", tmp_path / "s")
    assert result.exit_code == 2 and "unknown encoder fields" in result.output
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    result = run("segment", "--checkpoint", tmp_path / "junk.pt", "--frames", tiny_dataset, "--out", tmp_path / "s")
    assert result.exit_code == 2 and "junk.pt" in result.output
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", no_depth, "--split-from", tiny_pairs,
                 "--out", tmp_path / "s")
    assert result.exit_code == 2 and "another frame dataset" in result.output
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--split-from", tiny_pairs,
                 "--split", "holdout", "--out", tmp_path / "s")
    assert result.exit_code == 2 and "no split 'holdout'" in result.output


def test_codebook_curves_features_and_report(tiny_checkpoint, tiny_dataset, tmp_path):
    result = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--out", tmp_path / "book.png")
    assert result.exit_code == 0, result.output
    book = cv2.imread(str(tmp_path / "book.png"))
    assert book.shape[0] > 48 and book.shape[1] > 48
    run_dir = tiny_checkpoint.parent.parent
    result = run("curves", run_dir)
    assert result.exit_code == 0 and cv2.imread(str(run_dir / "curves.png")) is not None
    assert run("curves", tmp_path).exit_code == 2
    result = run("export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 5,
                 "--grid", 4, "--out", tmp_path / "feats", "--no-progress")
    assert result.exit_code == 0, result.output
    table = pq.read_table(tmp_path / "feats/features.parquet")
    meta = json.loads((tmp_path / "feats/meta.json").read_text())
    assert table.num_rows == 5 and meta["shapes"] == {"codes": [24, 24], "instance": [4, 4, 64]}
    assert len(table.column("codes")[0]) == 24 * 24 and len(table.column("instance")[0]) == 4 * 4 * 64
    seg = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 4,
              "--out", tmp_path / "seg", "--no-progress")
    do = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 4,
             "--protocol", "all", "--out", tmp_path / "do.json", "--no-progress")
    assert seg.exit_code == 0 and do.exit_code == 0
    described = json.loads((tmp_path / "seg/classes.json").read_text())["classes"]
    assert "Wall" in {c["class_name"] for c in described}  # not scored by the paper protocol, yet a code holds it
    result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 0 and "depth order" in result.output and "kmeans_rgb" in result.output
    assert "FG class" in result.output and "NMI fg" in result.output and "kmeans_global_rgb" in result.output
    metrics = json.loads((tmp_path / "seg/metrics.json").read_text())
    del metrics["ari_class"]  # as an older segment wrote it
    (tmp_path / "seg/metrics.json").write_text(json.dumps(metrics))
    result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 2 and "older nrc-model segment" in result.output


def test_codebook_is_encoded_as_its_name_says(tiny_checkpoint, tiny_dataset, tmp_path):
    signatures = {"book.png": b"\x89PNG", "book.jpg": b"\xff\xd8\xff", "book.JPEG": b"\xff\xd8\xff"}
    for name, signature in signatures.items():
        result = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
                     "--out", tmp_path / name)
        assert result.exit_code == 0 and (tmp_path / name).read_bytes().startswith(signature), (name, result.output)
    result = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--out", tmp_path / "book.webp")
    assert result.exit_code == 2 and "--out" in result.output and ".jpg" in result.output
    assert not (tmp_path / "book.webp").exists()


def test_report_and_curves_name_a_broken_input_file(tiny_checkpoint, tiny_dataset, tmp_path):
    seg = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
              "--out", tmp_path / "seg", "--no-progress")
    assert seg.exit_code == 0, seg.output
    depth = {"{": "not a readable JSON file", "[1]": "not a JSON object",
             '{"n_pairs": 3}': "no accuracy, baseline (written by an older nrc-model depth-order"}
    for text, says in depth.items():  # a KeyError traceback, or a JSON error naming no file
        (tmp_path / "do.json").write_text(text)
        result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
        assert result.exit_code == 2 and f"{tmp_path / 'do.json'}: " in result.output and says in result.output, \
            (text, result.output)
        assert len(result.output.strip().splitlines()) == 1
    (tmp_path / "run").mkdir()
    logs = {"garbage\n": "line 1 is not JSON",
            '{"step": 1, "loss": 0.1, "psnr": 9, "active_codes": 3}\n{"step": 2}\n': "line 2 lacks loss, psnr"}
    for text, says in logs.items():
        (tmp_path / "run/metrics.jsonl").write_text(text)
        result = run("curves", tmp_path / "run")
        where = f"{tmp_path / 'run/metrics.jsonl'}: "
        assert result.exit_code == 2 and where in result.output and says in result.output, (text, result.output)
        assert len(result.output.strip().splitlines()) == 1


def test_codebook_features_and_report_refuse_bad_input(tiny_checkpoint, tiny_dataset, tmp_path):
    cases = [
        (["codebook", "--checkpoint", tmp_path / "none.pt", "--frames", tiny_dataset, "--out", tmp_path / "b.png"], "no such checkpoint"),
        (["codebook", "--checkpoint", tiny_checkpoint, "--frames", tmp_path / "nope", "--out", tmp_path / "b.png"], "no such dataset"),
        (["export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--grid", 0,
          "--out", tmp_path / "f", "--no-progress"], "--grid must be at least 1"),
        (["export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 0,
          "--out", tmp_path / "f", "--no-progress"], "--max-frames must be at least 1"),
        (["report", "--segment", tmp_path / "nope", "--depth-order", tmp_path / "nope.json"], "nope"),
        (["export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--grid", 100000,
          "--out", tmp_path / "f", "--no-progress"], "--grid 100000 is larger than the feature map (24 x 24 cells"),
        (["depth-order", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--stride", 100000,
          "--out", tmp_path / "d.json", "--no-progress"], "--stride 100000 is larger than frame"),
    ]
    for args, message in cases:
        result = run(*args)
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1

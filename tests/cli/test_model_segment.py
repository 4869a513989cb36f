"""nrc-model segment end to end on the tiny checkpoint: masks, vis, metrics and the tables; bad
input in one line."""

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
from nrc_data.geometry.camera import pose_from_heading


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


def test_bad_inputs_get_one_line_errors(tiny_checkpoint, tiny_dataset, tiny_pairs, tmp_path):
    no_depth = write_frames(tmp_path / "nodepth", [pose_from_heading([0, 1.5, 0], 0.0)] * 3, depth=False)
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
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--device", "cuda",
                 "--out", tmp_path / "s")
    if not torch.cuda.is_available():
        assert result.exit_code == 2 and "error: --device cuda: no CUDA device here" in result.output


# --- one run per folder; frames without labels -------------------------------------------------

def test_a_rerun_into_the_same_out_leaves_nothing_of_the_older_run(tiny_checkpoint, tiny_dataset, tmp_path):
    args = ("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--out", tmp_path / "seg",
            "--no-progress")
    assert run(*args, "--max-frames", 10).exit_code == 0
    result = run(*args, "--max-frames", 3)
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "seg/metrics.json").read_text())
    keys = {r["key"] for r in metrics["per_frame"]}
    assert metrics["frames"] == 3 and len(keys) == 3  # was: 11 masks beside a metrics.json saying 3
    assert {p.stem for p in (tmp_path / "seg/masks").iterdir()} == keys == {p.stem for p in (tmp_path / "seg/vis").iterdir()}
    assert sorted(p.name for p in (tmp_path / "seg").iterdir()) == \
        [".nrc-segment", ".nrc.lock", "categories.png", "classes.json", "masks", "metrics.json", "vis"]


def test_a_folder_holding_anything_else_is_refused_and_left_as_it_was(tiny_checkpoint, tiny_dataset, tmp_path):
    (tmp_path / "seg").mkdir()
    (tmp_path / "seg/notes.txt").write_text("mine")
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
                 "--out", tmp_path / "seg", "--no-progress")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert f"{tmp_path / 'seg'}: not empty and not a segment output (holds notes.txt)" in result.output
    assert sorted(p.name for p in (tmp_path / "seg").iterdir()) == [".nrc.lock", "notes.txt"]


def test_a_second_segment_into_the_same_out_is_refused_while_the_first_runs(tiny_checkpoint, tiny_dataset, tmp_path):
    from conftest import lock_holder

    holder = lock_holder(tmp_path / "seg")  # as another run holding it
    try:
        result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
                     "--out", tmp_path / "seg", "--no-progress")
    finally:
        holder.kill()
        holder.wait()
    assert result.exit_code == 2 and f"{tmp_path / 'seg'}: in use by another run" in result.output
    assert not (tmp_path / "seg/masks").exists()


def test_frames_without_instance_maps_get_masks_and_figures_and_are_said_to_be_unscored(tiny_checkpoint, tmp_path):
    poses = [pose_from_heading([0, 1.5, 0], h) for h in (0.0, 0.5, 1.0)]
    frames = write_frames(tmp_path / "import", poses, size=(48, 48), inst=False)  # as an import without labels
    result = run("segment", "--checkpoint", tiny_checkpoint, "--frames", frames, "--out", tmp_path / "seg",
                 "--no-progress", "--verbose")
    assert result.exit_code == 0, result.output  # was: "frame ... has no inst field; this command needs instance maps"
    assert "nothing scored (no frame has an instance map)" in result.output and "unscored" in result.output
    metrics = json.loads((tmp_path / "seg/metrics.json").read_text())
    assert metrics["frames"] == 3 and metrics["scored_frames"] == 0 and metrics["per_frame"] == []
    assert all(metrics[k] is None for k in ("ari", "fg_ari", "category_nmi", "code_purity_fg"))
    assert all(b["ari"] is None for b in metrics["baselines"].values())
    for key in ("s000000_v00_t0000", "s000000_v00_t0002"):
        assert cv2.imread(str(tmp_path / f"seg/masks/{key}.png"), cv2.IMREAD_UNCHANGED).shape == (48, 48)
        assert cv2.imread(str(tmp_path / f"seg/vis/{key}.png")).shape == (48, 96, 3)  # image, prediction
    codes = json.loads((tmp_path / "seg/classes.json").read_text())["codes"]
    assert codes and all(c["majority_class_name"] is None for c in codes) and sum(c["pixels"] for c in codes) == 3 * 48 * 48
    assert cv2.imread(str(tmp_path / "seg/categories.png")).shape[0] >= 52 * min(16, len(codes))
    depth = run("depth-order", "--checkpoint", tiny_checkpoint, "--frames", frames, "--out", tmp_path / "do.json",
                "--no-progress")
    assert depth.exit_code == 0, depth.output
    assert depth.output.strip() == "depth order, protocol paper: nothing scored (none of the 3 frames has both depth and an instance map)"
    assert json.loads((tmp_path / "do.json").read_text())["accuracy"] is None
    report = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
    assert report.exit_code == 0 and "nothing scored" in report.output
    sheet = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", frames, "--out", tmp_path / "codebook.png")
    assert sheet.exit_code == 0 and cv2.imread(str(tmp_path / "codebook.png")) is not None


def test_a_rerun_refuses_a_folder_where_the_user_added_files_and_leaves_them(tiny_checkpoint, tiny_dataset, tmp_path):
    args = ("segment", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
            "--out", tmp_path / "sg2", "--no-progress")
    assert run(*args).exit_code == 0
    (tmp_path / "sg2/notes").mkdir()
    (tmp_path / "sg2/notes/important.txt").write_text("mine")
    (tmp_path / "sg2/README.user").write_text("mine too")
    before = sorted(p.relative_to(tmp_path) for p in (tmp_path / "sg2").rglob("*"))
    result = run(*args)
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output  # was: exit 0, both gone
    assert f"{tmp_path / 'sg2'}: holds README.user, which is no file of a segment output" in result.output
    assert sorted(p.relative_to(tmp_path) for p in (tmp_path / "sg2").rglob("*")) == before
    assert (tmp_path / "sg2/notes/important.txt").read_text() == "mine"

"""The benchmark scripts refuse bad options in one line, before making any data."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import ROOT

from nrc_data.run.lock import output_lock


@pytest.mark.parametrize("script, args", [("loader.py", ["--rounds", "0"]), ("loader.py", ["--batches", "-1"]),
                                          ("loader.py", ["--epochs", "1"]),
                                          ("loader_breakdown.py", ["--rounds", "0"]), ("scale.py", ["--frames", "10"]),
                                          ("scale.py", ["--frames", "100", "--workers", "0"])])
def test_a_bad_count_is_a_one_line_error(script, args):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True,
                            text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0 and result.stdout == ""
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and "at least 1" in result.stderr


# A scale rehearsal (two sizes, every stage): `make bench` runs it (pytest -m slow).
@pytest.mark.slow
def test_the_scale_rehearsal_prints_each_stage_at_both_sizes_and_their_growth(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "scale.py"), "--frames", "100",
                             "--resolution", "32", "--workers", "1", "--batch-size", "2", "--out", str(tmp_path / "s")],
                            capture_output=True, text=True, timeout=900, cwd=ROOT)  # against a hang only
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    figures = json.loads(lines[0])
    stages = {"collect": "frames", "shard": "pairs", "verify": "samples", "loader": "pairs"}
    assert sorted(figures["sizes"]) == ["10", "100"]
    for size in figures["sizes"].values():
        for stage, unit in stages.items():
            f = size[stage]
            assert f[unit] > 0 and f["seconds"] > 0 and f["peak_rss_mb"] > 10 and f["bytes_on_disk"] > 0
            assert abs(f[f"{unit}_per_s"] - f[unit] / f["seconds"]) < 0.1 + 0.01 * f[f"{unit}_per_s"]
    assert figures["sizes"]["100"]["collect"]["frames"] == 100 and figures["sizes"]["10"]["collect"]["frames"] == 10
    small, large = figures["sizes"]["10"], figures["sizes"]["100"]
    for stage, unit in stages.items():
        per_item = (large[stage]["seconds"] / large[stage][unit]) / (small[stage]["seconds"] / small[stage][unit])
        assert abs(figures["growth"][stage]["time_per_item"] - per_item) < 0.01
        assert set(figures["growth"][stage]) == {"time_per_item", "peak_rss", "cpu_time_per_item"}
    assert figures["all_goals_met"] == all(figures["goals"].values()) and len(figures["goals"]) == 7


@pytest.mark.parametrize("args", [["--minutes", "0"], ["--minutes", "-1"], ["--steps", "0"], ["--scenes", "4"],
                                  ["--curve-every", "0"], ["--config", "missing.json"], ["--init-from", "missing.pth"],
                                  ["--min-baseline", "-1"]])
def test_the_quality_benchmark_refuses_bad_options_in_one_line_before_making_data(tmp_path, args):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "quality.py"), "--out", str(tmp_path / "q"), *args],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0 and result.stdout == "" and not (tmp_path / "q").exists()
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and result.stderr.startswith("quality.py: ")


# A benchmark run at its own scale (2000 frames, 300 evaluated by five methods, twice): ~100 s of the
# suite's ~9 minutes on 2 cores; `make bench` runs it (pytest -m slow).
@pytest.mark.slow
def test_the_quality_benchmark_scores_nrc_and_every_baseline_in_one_json_line(tmp_path, tiny_checkpoint):
    config = tmp_path / "small.json"
    config.write_text(json.dumps({"batch_size": 2, "rays": 16}))
    # A budget in steps: the same run on a busy machine (--minutes 0.1 ran too few steps there for a curve).
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "quality.py"), "--out", str(tmp_path / "q"),
                             "--scenes", "5", "--steps", "15", "--preset", "tiny", "--config", str(config),
                             "--curve-every", "5", "--init-from", str(tiny_checkpoint)],
                            capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert f"quality.py: {tiny_checkpoint}: loaded the encoder of an nrc checkpoint" in result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    q = json.loads(lines[0])
    assert q["steps"] == 15 and q["preset"] == "tiny" and q["config"] == str(config)
    assert Path(q["checkpoint"]).parent.parent.name == "run-tiny-15steps-small"
    assert Path(q["checkpoint"]).is_file() and (Path(q["checkpoint"]).parents[1] / "quality_curves.png").is_file()
    assert set(q["methods"]) == {"nrc", "kmeans_rgb", "kmeans_rgb_xy", "kmeans_global_rgb", "random"}
    scores = {"ari", "fg_ari", "ari_class", "fg_ari_class", "category_nmi", "category_nmi_fg"}
    assert all(set(m) == scores and all(-1 <= v <= 1 for v in m.values()) for m in q["methods"].values())
    assert [c["step"] for c in q["curve"]] == [5, 10, 15] and all(scores <= set(c) for c in q["curve"])
    assert q["active_codes_first"] >= 1 and q["active_codes_last"] >= 1
    # and from the weights given, with the same settings and budget: its NRC scores against scratch's
    init = q["init"]
    assert init["init_from"] == str(tiny_checkpoint) and init["steps"] == 15
    assert init["init_sha256"] == hashlib.sha256(tiny_checkpoint.read_bytes()).hexdigest()
    assert set(init["methods"]) == {"nrc"} and Path(init["checkpoint"]).parent.parent.name.endswith("-init-last")
    assert set(q["init_minus_scratch"]) == scores | {"psnr_last"}
    assert q["init_minus_scratch"]["ari"] == pytest.approx(init["methods"]["nrc"]["ari"] - q["methods"]["nrc"]["ari"],
                                                           abs=1e-4)


def test_the_quality_benchmark_refuses_weights_that_do_not_fit_before_making_data(tmp_path):
    from conftest import resnet34_state_dict

    torch.save(resnet34_state_dict(), tmp_path / "resnet34.pth")
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "quality.py"), "--out", str(tmp_path / "q"),
                             "--preset", "small", "--init-from", str(tmp_path / "resnet34.pth")],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0 and result.stdout == "" and not (tmp_path / "q").exists()
    assert result.stderr.strip().splitlines() == [
        f"quality.py: {tmp_path / 'resnet34.pth'}: a ResNet34's weights fit only an encoder of width 64 and blocks "
        "(3, 4, 6), as the paper preset's; this model's has width 8 and blocks (1, 1, 1)"]


def test_the_quality_benchmark_refuses_an_out_another_run_holds(tmp_path):
    with output_lock(tmp_path / "q", "another quality.py"):
        result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "quality.py"), "--out", str(tmp_path / "q")],
                                capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0 and result.stdout == "" and not (tmp_path / "q" / "data").exists()
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert f"{tmp_path / 'q'}: in use by another run" in result.stderr


def test_what_codes_carry_reports_codes_features_and_depth_in_one_json_line(tiny_checkpoint, tiny_dataset, tiny_pairs):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "what_codes_carry.py"), str(tiny_checkpoint),
                             "--frames", str(tiny_dataset), "--split-from", str(tiny_pairs), "--max-frames", "4",
                             "--depth-frames", "2"], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["frames"] == 4 and figures["codes"] >= 1
    assert all(0 <= v <= 1 for v in figures["nmi"].values()) and "colour" in figures["features_class_nmi_fg"]
    assert figures["depth"]["abs_rel"] >= 0 and -1 <= figures["depth"]["correlation"] <= 1


@pytest.mark.parametrize("args, message", [(["--max-frames", "0"], "need --max-frames >= 1"),
                                           ([], "missing.pt: no such checkpoint")])
def test_what_codes_carry_refuses_bad_input_in_one_line(tmp_path, args, message):
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "what_codes_carry.py"), str(tmp_path / "missing.pt"),
                             "--frames", str(tmp_path), "--split-from", str(tmp_path), *args],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0 and result.stdout == ""
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and message in result.stderr


def test_the_restart_figures_time_both_loaders_over_the_same_epochs(tiny_pairs):
    from nrc_data.loading.bench import bench_epochs

    figures = bench_epochs(tiny_pairs, workers=1, epochs=2, epoch_batches=2, batch_size=2, rounds=1)
    assert {k: figures[k] for k in ("workers", "epochs", "epoch_batches")} == {"workers": 1, "epochs": 2, "epoch_batches": 2}
    assert figures["restarting_s"] > 0 and figures["persistent_s"] > 0
    ratio = figures["restarting_s"] / figures["persistent_s"]
    assert abs(figures["ratio_restarting_vs_persistent"] - ratio) < 0.01 * ratio + 1e-3
    assert figures["restart_cost_s"] == pytest.approx(figures["restarting_s"] - figures["persistent_s"], abs=2e-3)
    with pytest.raises(ValueError, match="need epochs >= 2"):
        bench_epochs(tiny_pairs, workers=1, epochs=1, epoch_batches=2, batch_size=2, rounds=1)


def test_the_covisibility_benchmark_refuses_too_few_frames_in_one_line():
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "covisibility.py"), "--frames", "8"],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0 and result.stdout == ""
    assert result.stderr.strip() == "covisibility.py: --frames must be at least 40 (4 videos of 10)"


def test_the_quality_benchmark_keeps_the_pairs_of_other_pair_options_apart():
    import importlib.util

    from nrc_data.datasets.shard import ShardConfig

    spec = importlib.util.spec_from_file_location("quality", ROOT / "benchmarks" / "quality.py")
    quality = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(quality)
    protocol = ShardConfig(window=5, max_angle=30.0, split=quality.SPLIT, seed=quality.SEED)
    assert quality.pair_options("window", None) == ("pairs", protocol)  # the protocol's pairs keep their name
    name, cfg = quality.pair_options("window", 0.2)
    assert name == "pairs-min-baseline-0.2" and cfg.min_baseline == 0.2
    assert cfg.record(["rgb"]) == {**protocol.record(["rgb"]), "min_baseline": 0.2}
    assert quality.pair_options("nearest", 0.25)[0] == "pairs-nearest-min-baseline-0.25"

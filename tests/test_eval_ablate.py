"""nrc-model ablate: the four rows of the paper's Table 5 end to end on a tiny budget, resumed
after an interruption without retraining what is done."""

import json
import signal

import pytest
from click.testing import CliRunner

from cli.model import main
from nrc_model.eval.ablate import VARIANTS, AblationConfig, AblationProgress, ablate


def args(tiny_dataset, tiny_pairs, out, *extra):
    return ["ablate", "--shards", tiny_pairs, "--frames", tiny_dataset, "--split-from", tiny_pairs, "--out", out,
            "--workers", 0, "--max-frames", 3, "--no-progress", *extra]


def run(*a):
    return CliRunner().invoke(main, [str(x) for x in a])


def steps_logged(run_dir):
    return [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_ablate_trains_and_scores_the_four_rows_and_keeps_finished_ones(tiny_dataset, tiny_pairs, tmp_path):
    out = tmp_path / "abl"
    result = run(*args(tiny_dataset, tiny_pairs, out, "--steps", 2))
    assert result.exit_code == 0, result.output
    table = result.output.splitlines()
    assert [line.split("  ")[0] for line in table[-4:]] == [v.label for v in VARIANTS]
    assert table[-5].split() == ["variant", "ARI", "FG-ARI", "class", "NMI", "fg", "codes", "PSNR", "steps"]
    rows = json.loads((out / "ablation.json").read_text())["rows"]
    assert set(rows) == {v.name for v in VARIANTS}
    for v in VARIANTS:
        row = rows[v.name]
        assert row["step"] == 2 and row["frames"] == 3 and row["final_psnr"] > 0
        assert all(row[k] is None or -1 <= row[k] <= 1 for k in ("ari", "fg_ari_class", "category_nmi_fg"))
        model = json.loads((out / v.name / "config.json").read_text())["model"]
        assert model["variation"]["enabled"] == v.variation and model["codebook"]["learned_size"] == v.learned_size
        assert (row["active_codes"] == 25) == (not v.learned_size)  # the learned rows start from 10 codes
        assert (out / v.name / "seg/metrics.json").is_file()
    stamps = {v.name: (out / v.name / "checkpoints/last.pt").stat().st_mtime_ns for v in VARIANTS}
    again = run(*args(tiny_dataset, tiny_pairs, out, "--steps", 2))
    assert again.exit_code == 0 and again.output.count(": done") == 4 and "trains" not in again.output
    assert stamps == {v.name: (out / v.name / "checkpoints/last.pt").stat().st_mtime_ns for v in VARIANTS}
    other = run(*args(tiny_dataset, tiny_pairs, out, "--steps", 3))
    assert other.exit_code == 2 and "other arguments (steps)" in other.output


class Recorder(AblationProgress):
    """Records row statuses; Ctrl-C in row ``interrupt_row`` at its step ``interrupt_step``."""

    def __init__(self, interrupt_row=None, interrupt_step=None):
        self.status, self.row_index = [], None
        self.interrupt_row, self.interrupt_step = interrupt_row, interrupt_step

    def row(self, index, variant, status):
        self.status.append((index, status))
        self.row_index = index

    def step(self, row, fraction):
        if self.row_index == self.interrupt_row and row["step"] == self.interrupt_step:
            signal.raise_signal(signal.SIGINT)  # as Ctrl-C: train saves last.pt at this step and stops


def test_an_interrupted_row_resumes_its_training_and_done_rows_are_kept(tiny_dataset, tiny_pairs, tmp_path):
    cfg = AblationConfig(shards=str(tiny_pairs), frames=str(tiny_dataset), split_from=str(tiny_pairs),
                         out=str(tmp_path / "abl"), steps=3, workers=0, max_frames=2)
    with pytest.raises(KeyboardInterrupt):
        ablate(cfg, Recorder(interrupt_row=1, interrupt_step=2))
    saved = json.loads((tmp_path / "abl/ablation.json").read_text())
    assert list(saved["rows"]) == ["fixed"]
    recorder = Recorder()
    result = ablate(cfg, recorder)
    assert recorder.status[:2] == [(0, "done"), (1, "resumes training")] and (2, "trains") in recorder.status
    assert set(result["rows"]) == {v.name for v in VARIANTS}
    assert steps_logged(tmp_path / "abl/learned") == [1, 2, 3]  # each step once
    assert all(r["step"] == 3 for r in result["rows"].values())


def test_a_minutes_budget_ends_each_row_by_the_clock(tiny_dataset, tiny_pairs, tmp_path):
    out = tmp_path / "abl"
    result = run(*args(tiny_dataset, tiny_pairs, out, "--minutes", 0.0005))  # 30 ms: one step each
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "ablation.json").read_text())["rows"]
    assert [r["step"] for r in rows.values()] == [1, 1, 1, 1]
    assert all(r["train_seconds"] >= 0.03 for r in rows.values())
    both = run(*args(tiny_dataset, tiny_pairs, tmp_path / "b", "--minutes", 1, "--steps", 2))
    assert both.exit_code == 2 and "give one budget" in both.output
    assert run(*args(tiny_dataset, tiny_pairs, tmp_path / "c", "--minutes", "nan")).exit_code == 2


def test_a_first_run_that_failed_before_any_training_does_not_bind_the_out_to_its_arguments(tiny_dataset, tiny_pairs,
                                                                                            tmp_path):
    out = tmp_path / "abl"
    bad = args(tiny_dataset, tiny_pairs, out, "--steps", 1)
    bad[bad.index("--shards") + 1] = tmp_path / "nope"
    typo = run(*bad)  # fails at the first row's training, after ablation.json was written
    assert typo.exit_code == 2 and "nope" in typo.output
    fixed = run(*args(tiny_dataset, tiny_pairs, out, "--steps", 1))  # was: "holds an ablation made with other arguments"
    assert fixed.exit_code == 0, fixed.output
    assert json.loads((out / "ablation.json").read_text())["config"]["shards"] == str(tiny_pairs)
    other = run(*args(tiny_dataset, tiny_pairs, out, "--steps", 2))  # rows made: other arguments are refused
    assert other.exit_code == 2 and "other arguments (steps)" in other.output


class FakeClock:
    """time.monotonic advancing one second per call: a row's time budget without waiting."""

    def __init__(self):
        self.now = 0.0

    def monotonic(self):
        self.now += 1.0
        return self.now


class FailAt(AblationProgress):
    """Records the budget fractions of row 0's steps; fails its training at ``step``."""

    def __init__(self, step):
        self.fail_step, self.fractions = step, []

    def step(self, row, fraction):
        self.fractions.append(fraction)
        if row["step"] == self.fail_step:
            raise RuntimeError("a crash before the row's first checkpoint")


def test_a_row_that_restarts_from_scratch_gets_its_whole_time_budget_again(tiny_dataset, tiny_pairs, tmp_path,
                                                                           monkeypatch):
    # A row whose run died before its first checkpoint (a crash, a kill as last.pt was being
    # written) restarts from step 0: the time of the steps thrown away must not count.
    monkeypatch.setattr("nrc_model.eval.ablate.time", FakeClock())
    cfg = AblationConfig(shards=str(tiny_pairs), frames=str(tiny_dataset), split_from=str(tiny_pairs),
                         out=str(tmp_path / "abl"), minutes=100, workers=0, max_frames=2)
    attempts = [FailAt(3), FailAt(3)]
    for attempt in attempts:
        with pytest.raises(RuntimeError, match="crash"):
            ablate(cfg, attempt)
    assert attempts[1].fractions == attempts[0].fractions  # each from no time spent

"""nrc_model/eval/ablate.py: an interrupted row resumes its training and keeps done rows; a row
restarted from scratch gets its whole time budget again."""

import json
import signal

import pytest

from nrc_model.eval.ablate import AblationProgress, TimeBudget, ablate, final_psnr
from nrc_model.eval.configs import VARIANTS, AblationConfig


def steps_logged(run_dir):
    return [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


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


@pytest.mark.parametrize("steps, says", [
    ({"\u00b2": 1.0}, "got a key '²'"),  # str.isdigit takes "²": was int()'s error, naming no file
    ({"9" * 5000: 1.0}, "got a key '9999"),  # was the digits limit's error
])
def test_a_budget_file_whose_keys_are_not_steps_is_one_error_naming_it(tmp_path, steps, says):
    (tmp_path / "budget.json").write_text(json.dumps({"seconds_at_step": steps}))
    with pytest.raises(ValueError, match=f"^{tmp_path / 'budget.json'}: seconds_at_step must map steps to seconds") as e:
        TimeBudget(tmp_path / "budget.json", 1.0, 10, 100, resumed_step=10)
    assert says in str(e.value)


def test_a_metrics_log_with_a_psnr_that_is_no_number_is_one_error_naming_it(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "psnr": 9.5}\n{"step": 2, "psnr": "x"}\n')
    with pytest.raises(ValueError, match=f"^{tmp_path / 'metrics.jsonl'}: line 2: psnr must be a number, got 'x'$"):
        final_psnr(tmp_path)  # was a TypeError traceback, summing strings

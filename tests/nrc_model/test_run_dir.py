"""nrc_model/run_dir.py: the run directory's files and the metrics log cut back to a step."""

import json

from nrc_model.run_dir import (
    last_checkpoint,
    log_row,
    metrics_log,
    numbered_checkpoint,
    truncate_metrics,
    write_run_config,
)


def test_the_files_of_a_run_directory(tmp_path):
    assert last_checkpoint(tmp_path) == tmp_path / "checkpoints/last.pt"
    assert numbered_checkpoint(tmp_path, 30) == tmp_path / "checkpoints/step-0000030.pt"
    write_run_config(tmp_path, {"steps": 3}, {"encoder": {}}, 2)
    assert json.loads((tmp_path / "config.json").read_text()) == {"train": {"steps": 3}, "model": {"encoder": {}},
                                                                  "world_size": 2}


def test_the_log_keeps_the_rows_up_to_the_step_and_drops_a_line_cut_short(tmp_path):
    truncate_metrics(tmp_path, 3)  # no log yet: nothing to do
    assert not metrics_log(tmp_path).exists()
    for step in (1, 2, 3, 4):
        log_row(tmp_path, {"step": step, "loss": 0.5})
    with open(metrics_log(tmp_path), "a") as f:
        f.write('{"step": 5, "lo')  # a kill mid-line
    truncate_metrics(tmp_path, 2)
    assert [json.loads(line)["step"] for line in metrics_log(tmp_path).read_text().splitlines()] == [1, 2]


def test_a_resume_drops_lines_of_the_log_that_are_no_rows_however_they_fail_to_parse(tmp_path):
    log_row(tmp_path, {"step": 1, "loss": 0.5})
    with open(metrics_log(tmp_path), "a") as f:  # pasted or damaged lines: nested too deeply, an int past 4300 digits
        f.write("[" * 100000 + "]" * 100000 + "\n" + "1" * 5000 + "\n" + '{"step": "x"}\n' + "[]\n")
    log_row(tmp_path, {"step": 2, "loss": 0.4})
    truncate_metrics(tmp_path, 2)
    assert [json.loads(line)["step"] for line in metrics_log(tmp_path).read_text().splitlines()] == [1, 2]

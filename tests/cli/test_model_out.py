"""nrc-model's --out of the wrong kind is refused in one line before any work, and Ctrl-C in an
evaluation command ends it with exit 130 and a line saying what was kept."""

import pytest
from click.testing import CliRunner

from cli.model import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], prog_name="nrc-model")


def evaluation(command, checkpoint, frames, out, *extra):
    return run(command, "--checkpoint", checkpoint, "--frames", frames, "--max-frames", 2, "--out", out,
               "--no-progress", *extra)


@pytest.mark.parametrize("command", ["segment", "export-features", "train"])
def test_an_out_folder_that_is_a_file_is_one_line_naming_it(tiny_checkpoint, tiny_dataset, tiny_pairs, tmp_path,
                                                            command):
    (tmp_path / "afile").write_text("mine")
    for out, file in ((tmp_path / "afile", tmp_path / "afile"), (tmp_path / "afile/sub", tmp_path / "afile")):
        if command == "train":
            result = run("train", "--shards", tiny_pairs, "--out", out, "--steps", 1, "--no-progress")
        else:
            result = evaluation(command, tiny_checkpoint, tiny_dataset, out)
        # was "[Errno 17] File exists" (or "[Errno 20] Not a directory")
        assert result.exit_code == 2 and result.output == f"nrc-model {command}: error: {file}: is a file, not a folder\n"
    assert (tmp_path / "afile").read_text() == "mine"


@pytest.mark.parametrize("command", ["segment", "export-features", "train"])
def test_an_out_folder_that_is_a_dangling_symlink_is_one_line_naming_it(tiny_checkpoint, tiny_dataset, tiny_pairs,
                                                                        tmp_path, command):
    (tmp_path / "dl").symlink_to(tmp_path / "nowhere")
    if command == "train":
        result = run("train", "--shards", tiny_pairs, "--out", tmp_path / "dl", "--steps", 1, "--no-progress")
    else:
        result = evaluation(command, tiny_checkpoint, tiny_dataset, tmp_path / "dl")
    assert result.exit_code == 2 and result.output == (  # was "[Errno 17] File exists: '.../dl'"
        f"nrc-model {command}: error: {tmp_path / 'dl'}: a symlink to {tmp_path / 'nowhere'}, which does not exist; "
        "make that folder, or use another\n")
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("command, out", [("depth-order", "seg"), ("codebook", "book.png")])
def test_an_out_file_that_is_a_folder_is_refused_before_any_work(tiny_checkpoint, tiny_dataset, tmp_path, monkeypatch,
                                                                  command, out):
    (tmp_path / out).mkdir()

    def no_work(*args, **kwargs):
        raise AssertionError("the model was loaded: the evaluation ran before its output was checked")

    monkeypatch.setattr(f"nrc_model.eval.{'depth_order' if command == 'depth-order' else 'figures'}.load_model", no_work)
    result = evaluation(command, tiny_checkpoint, tiny_dataset, tmp_path / out)  # was "[Errno 21]" after the work
    assert result.exit_code == 2 and result.output == f"nrc-model {command}: error: {tmp_path / out}: is a folder, not a file\n"


def ctrl_c(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("command, out, where, kept", [
    ("depth-order", "do.json", "depth_order.depth_map", "{out} not written; rerunning the same command starts over"),
    ("codebook", "book.png", "figures.frames_with_codes", "{out} not written; rerunning the same command starts over"),
    ("export-features", "feats", "features.read_frames",
     "nothing new written in {out}; rerunning the same command starts over"),
])
def test_ctrl_c_in_an_evaluation_is_exit_130_and_a_line_saying_what_was_kept(tiny_checkpoint, tiny_dataset, tmp_path,
                                                                            monkeypatch, command, out, where, kept):
    monkeypatch.setattr(f"nrc_model.eval.{where}", ctrl_c)
    result = evaluation(command, tiny_checkpoint, tiny_dataset, tmp_path / out)
    # was click's "Aborted!" and exit 1
    assert result.exit_code == 130
    assert result.output == f"nrc-model {command}: interrupted; {kept.format(out=tmp_path / out)}\n"
    assert not (tmp_path / out).is_file()


def test_ctrl_c_in_segment_says_no_run_is_finished_and_report_says_so_too(tiny_checkpoint, tiny_dataset, tmp_path,
                                                                         monkeypatch):
    monkeypatch.setattr("nrc_model.eval.segment._segment_frames", ctrl_c)
    result = evaluation("segment", tiny_checkpoint, tiny_dataset, tmp_path / "seg")
    assert result.exit_code == 130 and result.output == (
        f"nrc-model segment: interrupted; {tmp_path / 'seg'} holds no metrics.json, no finished segment run; "
        "rerunning the same command starts over\n")
    (tmp_path / "do.json").write_text("{}")
    result = run("report", "--segment", tmp_path / "seg", "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 2 and result.output == (  # was "[Errno 2] No such file ... seg/metrics.json"
        f"nrc-model report: error: {tmp_path / 'seg'}: holds no finished segment run (no metrics.json; an interrupted "
        "nrc-model segment: rerun it)\n")
    (tmp_path / "other").mkdir()
    result = run("report", "--segment", tmp_path / "other", "--depth-order", tmp_path / "do.json")
    assert result.exit_code == 2 and "other: holds no finished segment run (no metrics.json; is it an output" in \
        result.output

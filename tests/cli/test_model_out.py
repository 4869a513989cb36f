"""nrc-model's --out of the wrong kind is refused in one line before any work."""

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


@pytest.mark.parametrize("command, out", [("depth-order", "seg"), ("codebook", "book.png")])
def test_an_out_file_that_is_a_folder_is_refused_before_any_work(tiny_checkpoint, tiny_dataset, tmp_path, monkeypatch,
                                                                  command, out):
    (tmp_path / out).mkdir()

    def no_work(*args, **kwargs):
        raise AssertionError("the model was loaded: the evaluation ran before its output was checked")

    monkeypatch.setattr(f"nrc_model.eval.{'depth_order' if command == 'depth-order' else 'figures'}.load_model", no_work)
    result = evaluation(command, tiny_checkpoint, tiny_dataset, tmp_path / out)  # was "[Errno 21]" after the work
    assert result.exit_code == 2 and result.output == f"nrc-model {command}: error: {tmp_path / out}: is a folder, not a file\n"

"""nrc-model codebook and curves end to end on the tiny checkpoint and its run; bad input in one line."""

import cv2
from click.testing import CliRunner

from cli.model import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_codebook_draws_a_row_per_code_and_curves_plot_the_run(tiny_checkpoint, tiny_dataset, tmp_path):
    result = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--out", tmp_path / "book.png")
    assert result.exit_code == 0, result.output
    book = cv2.imread(str(tmp_path / "book.png"))
    assert book.shape[0] > 48 and book.shape[1] > 48
    run_dir = tiny_checkpoint.parent.parent
    result = run("curves", run_dir)
    assert result.exit_code == 0 and cv2.imread(str(run_dir / "curves.png")) is not None
    assert run("curves", tmp_path).exit_code == 2


def test_codebook_is_encoded_as_its_name_says(tiny_checkpoint, tiny_dataset, tmp_path):
    signatures = {"book.png": b"\x89PNG", "book.jpg": b"\xff\xd8\xff", "book.JPEG": b"\xff\xd8\xff"}
    for name, signature in signatures.items():
        result = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 2,
                     "--out", tmp_path / name)
        assert result.exit_code == 0 and (tmp_path / name).read_bytes().startswith(signature), (name, result.output)
    result = run("codebook", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--out", tmp_path / "book.webp")
    assert result.exit_code == 2 and "--out" in result.output and ".jpg" in result.output
    assert not (tmp_path / "book.webp").exists()


def test_curves_name_a_broken_metrics_log(tmp_path):
    (tmp_path / "run").mkdir()
    logs = {"garbage\n": "line 1 is not JSON",
            '{"step": 1, "loss": 0.1, "psnr": 9, "active_codes": 3}\n{"step": 2}\n': "line 2 lacks loss, psnr",
            # these were a RecursionError traceback, a digits limit and a float() error naming no file
            "[" * 100_000 + "]" * 100_000 + "\n": "line 1 is not JSON (nested too deeply)",
            '{"step": ' + "1" * 5000 + "}\n": "line 1 is not JSON (Exceeds the limit",
            '{"step": 1, "loss": 0.1, "psnr": "x", "active_codes": 3}\n': "line 1: psnr must be a number, got 'x'"}
    for text, says in logs.items():
        (tmp_path / "run/metrics.jsonl").write_text(text)
        result = run("curves", tmp_path / "run")
        where = f"{tmp_path / 'run/metrics.jsonl'}: "
        assert result.exit_code == 2 and where in result.output and says in result.output, (text, result.output)
        assert len(result.output.strip().splitlines()) == 1


def test_codebook_refuses_bad_input(tiny_checkpoint, tiny_dataset, tmp_path):
    cases = [
        (["--checkpoint", tmp_path / "none.pt", "--frames", tiny_dataset], "no such checkpoint"),
        (["--checkpoint", tiny_checkpoint, "--frames", tmp_path / "nope"], "no such dataset"),
    ]
    for args, message in cases:
        result = run("codebook", *args, "--out", tmp_path / "b.png")
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1

"""nrc-data bench-loader as a user runs it: one JSON line of figures, bad options in one line."""

import json

import pytest
from click.testing import CliRunner

from cli.data import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.mark.parametrize("args,message", [(["--rounds", "0"], "--rounds must be at least 1"),
                                          (["--batches", "0"], "--batches must be at least 1"),
                                          (["--workers", "one"], "--workers must be worker counts"),
                                          (["--workers", "0,99999999999999999999"], "--workers must be at most 1024")])
def test_bench_loader_refuses_bad_options_in_one_line(tiny_pairs, args, message):
    result = run("bench-loader", tiny_pairs, *args, "--no-progress")
    assert result.exit_code == 2 and message in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_bench_loader_prints_one_json_line_of_its_figures(tiny_pairs):
    result = run("bench-loader", tiny_pairs, "--batches", 2, "--batch-size", 2, "--rounds", 1, "--workers", "0",
                 "--no-progress")
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output.strip().splitlines()[-1])
    for name in ("decode_limit_pairs_per_s", "decode_into_batches_pairs_per_s", "main_convert_pairs_per_s",
                 "main_convert_pairs_per_s_compact", "pairs_per_s_1_worker_compact"):
        assert figures[name] > 0, name
    assert figures["pairs_per_s"]["0"] > 0
    assert figures["ratio_vs_decode_limit"] > 0

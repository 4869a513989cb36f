"""nrc-model ablate: the four rows of the paper's Table 5 end to end on a tiny budget, finished
rows kept, other arguments refused (datasets by content), a time budget, damaged files named."""

import json

import pytest
from click.testing import CliRunner

from cli.model import main
from nrc_model.eval.ablate import UNLIMITED_STEPS
from nrc_model.eval.configs import VARIANTS


def args(tiny_dataset, tiny_pairs, out, *extra):
    return ["ablate", "--shards", tiny_pairs, "--frames", tiny_dataset, "--split-from", tiny_pairs, "--out", out,
            "--workers", 0, "--max-frames", 3, "--no-progress", *extra]


def run(*a):
    return CliRunner().invoke(main, [str(x) for x in a])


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


def test_a_minutes_budget_ends_each_row_by_the_clock(tiny_dataset, tiny_pairs, tmp_path):
    out = tmp_path / "abl"
    result = run(*args(tiny_dataset, tiny_pairs, out, "--minutes", 0.0005))  # 30 ms: a step or a few, by the speed
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "ablation.json").read_text())["rows"]
    for v in VARIANTS:  # whatever the machine's speed: the clock, not a step count, ended each row
        logged = (out / v.name / "metrics.jsonl").read_text().splitlines()
        assert 1 <= rows[v.name]["step"] == len(logged) < UNLIMITED_STEPS
        assert rows[v.name]["train_seconds"] >= 0.03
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


def test_the_datasets_are_compared_by_content_not_by_the_paths_that_name_them(tiny_dataset, tiny_pairs, tmp_path,
                                                                              monkeypatch):
    import shutil

    from nrc_data.datasets.shard import ShardConfig, shard

    here, there = tmp_path / "here", tmp_path / "there"
    for root, seed in ((here, 3), (there, 4)):  # the same frames; pairs of another seed there
        shutil.copytree(tiny_dataset, root / "frames")
        shard(root / "frames", root / "pairs", ShardConfig(window=5, pairs_per_window=2, pairs_per_shard=10, seed=seed,
                                                          split=(("train", 0.34), ("val", 0.33), ("test", 0.33))))
    out = tmp_path / "abl"

    def ablate(shards, frames):
        return run("ablate", "--shards", shards, "--frames", frames, "--split-from", shards, "--out", out,
                   "--workers", 0, "--max-frames", 2, "--steps", 1, "--no-progress")

    monkeypatch.chdir(here)
    assert ablate("pairs", "frames").exit_code == 0
    again = ablate(here / "pairs", here / "frames")  # was: refused as "made with other arguments"
    assert again.exit_code == 0 and again.output.count(": done") == 4, again.output
    monkeypatch.chdir(there)
    other = ablate("pairs", "frames")  # the same strings, other data: was accepted
    assert other.exit_code == 2 and "other arguments (shards, split_from)" in other.output, other.output


@pytest.mark.parametrize("name, text, says", [
    ("ablation.json", "[1, 2]", "not a JSON object"),  # was a TypeError traceback
    ("ablation.json", '{"config": 1}', "no rows (written by an older nrc-model ablate"),  # was KeyError: 'rows'
    ("ablation.json", '{"config": 1, "rows": {}}', "config must be an object, got 1"),
    ("ablation.json", '{"config": {}, "rows": {"fixed": {"label": "NRC"}}}', "no rows.fixed.ari"),
    ("ablation.json", '{\n "config": {\n  "shards": "p', "not a readable JSON file (Unterminated string"),  # no name
    ("fixed/trained.json", '{"step": "2"}', "no train_seconds"),
    ("fixed/trained.json", '{"step": -2, "train_seconds": 1.0}', "step must be an integer >= 0, got -2"),
    ("fixed/trained.json", "[1", "not a readable JSON file"),
    ("ablation.json", "[" * 100_000 + "]" * 100_000, "not a readable JSON file (nested too deeply)"),  # a traceback
    ("fixed/trained.json", '{"step": ' + "9" * 5000 + "}", "not a readable JSON file (Exceeds the limit"),  # no file
])
def test_a_damaged_ablation_or_trained_file_is_one_line_naming_it(tiny_dataset, tiny_pairs, tmp_path, name, text, says):
    out = tmp_path / "abl"
    (out / name).parent.mkdir(parents=True)
    (out / name).write_text(text)
    result = run(*args(tiny_dataset, tiny_pairs, out, "--steps", 1))
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
    assert f"{out / name}: {says}" in result.output, result.output


def test_a_trained_json_whose_step_is_not_its_checkpoints_is_one_line_naming_it(tiny_dataset, tiny_pairs, tmp_path,
                                                                                 monkeypatch):
    out = tmp_path / "abl"

    def killed(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("nrc_model.eval.ablate._evaluate_row", killed)  # the first row trained, then Ctrl-C
    assert run(*args(tiny_dataset, tiny_pairs, out, "--steps", 1)).exit_code == 130
    monkeypatch.undo()
    (out / "fixed/trained.json").write_text('{"step": 999, "train_seconds": 1.0}')
    result = run(*args(tiny_dataset, tiny_pairs, out, "--steps", 1))
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output  # was: step 999
    assert (f"{out / 'fixed/trained.json'}: says step 999, but the row's {out / 'fixed/checkpoints/last.pt'} is at "
            "step 1") in result.output
    assert json.loads((out / "ablation.json").read_text())["rows"] == {}

"""nrc_model/configs.py: presets as data, the model config's round trip, TrainConfig's ranges
(errors naming fields), and resolve_config's layers."""

import dataclasses
from pathlib import Path
import json
import sys

import pytest

from nrc_data.run.errors import ConfigError
from nrc_model.configs import (
    PRESET_FIELDS,
    PRESETS,
    ModelConfig,
    TrainConfig,
    model_config,
    preset_model,
    resolve_config,
)


def test_model_config_round_trips_and_refuses_unknown_fields():
    cfg = preset_model("tiny")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown encoder fields"):
        ModelConfig.from_dict({"encoder": {"depth": 3}})
    with pytest.raises(ValueError, match="unknown preset"):
        preset_model("huge")


def test_a_config_file_and_flags_merge_section_by_section(tiny_pairs, tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"steps": 7, "model": {"codebook": {"lam": 20.0}}}))
    cfg = resolve_config({"shards": str(tiny_pairs), "out": str(tmp_path), "model": {"render": {"coarse": 8}}},
                         str(tmp_path / "c.json"))
    assert cfg.steps == 7 and cfg.model == {"codebook": {"lam": 20.0}, "render": {"coarse": 8}}


def test_the_fields_a_preset_sets_default_to_the_tiny_presets_and_every_preset_sets_them():
    assert {name: getattr(TrainConfig(), name) for name in PRESET_FIELDS} == PRESETS["tiny"]["train"]
    assert all(set(preset["train"]) == set(PRESET_FIELDS) for preset in PRESETS.values())
    assert all(preset_model(name) == ModelConfig.from_dict(preset["model"]) for name, preset in PRESETS.items())


@pytest.mark.parametrize("values, field, message", [
    ({"steps": 0}, "steps", "must be at least 1, got 0"),
    ({"batch_size": 0}, "batch_size", "must be at least 1, got 0"),
    ({"checkpoint_every": -2}, "checkpoint_every", "must be at least 1, got -2"),
    ({"workers": -1}, "workers", "must be at least 0, got -1"),
    ({"lr": float("inf")}, "lr", "must be a positive finite number (at most float32's 3.4e+38), got inf"),
    ({"seed": 2**31}, "seed", "must be in 0..2147483647, got 2147483648"),
    ({"device": "tpu"}, "device", "must be auto, cpu or cuda, got 'tpu'"),
])
def test_settings_out_of_range_are_config_errors_naming_their_field(values, field, message):
    with pytest.raises(ConfigError) as e:
        TrainConfig(**values)
    assert (e.value.field, e.value.message) == (field, message)


def test_model_overrides_are_checked_with_the_train_config():
    with pytest.raises(ValueError, match="^model config: render.coarse must be at least 1, got 0$"):
        TrainConfig(model={"render": {"coarse": 0}})
    with pytest.raises(ValueError, match="model config: encoder.width must be int, got '8'"):
        TrainConfig(model={"encoder": {"width": "8"}})  # was a TypeError's traceback
    assert model_config(TrainConfig(preset="small", model={"codebook": {"lam": 5.0}})).codebook.max_codes == 64


def test_layers_preset_then_file_then_command_line(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"preset": "small", "lr": 5e-4, "rays": 32}))
    cfg = resolve_config({"out": str(tmp_path), "rays": 16, "lr": None}, str(tmp_path / "c.json"))
    assert (cfg.preset, cfg.batch_size, cfg.lr, cfg.rays) == ("small", 8, 5e-4, 16)
    for text, says in [("[1]", "must hold a JSON object"), ('{"steps": "x"}', "c.json: steps must be int, got 'x'"),
                       ('{"stepz": 3}', "c.json: unknown keys ['stepz']"), ('{"preset": "huge"}', "unknown preset 'huge'"),
                       ('{"model": {"render": 3}}', "'model' must map sections")]:
        (tmp_path / "c.json").write_text(text)
        with pytest.raises(ValueError, match=says.replace("[", r"\[")):
            resolve_config({}, str(tmp_path / "c.json"))


def test_a_resume_takes_the_runs_settings_unless_given_anew_or_a_preset_is(tiny_checkpoint):
    from nrc_model.checkpoint import run_settings

    out, resumed = str(tiny_checkpoint.parent.parent), run_settings(tiny_checkpoint)  # tiny preset, workers 0, seed 0
    cfg = resolve_config({"out": out, "seed": 5}, None, resumed)
    assert (cfg.workers, cfg.seed, cfg.lr, cfg.steps) == (0, 5, 1e-3, 3)
    cfg = resolve_config({"out": out, "preset": "paper"}, None, resumed)
    assert (cfg.workers, cfg.lr, cfg.steps) == (0, 1e-4, 300000)  # the paper preset's over the run's


def test_the_config_module_imports_no_checkpoint_not_even_to_read_a_resume():
    """A resumed run's settings come in (RunSettings, read by checkpoint.run_settings): configs,
    which checkpoint imports, imports no checkpoint (resolve_config did, to read a resume)."""
    import ast

    import nrc_model.configs as configs

    tree = ast.parse(Path(configs.__file__).read_text())
    imported = ({n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
                | {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names})
    assert not [m for m in imported if m.startswith(("nrc_model.checkpoint", "nrc_model.run_dir", "torch"))]


def test_resolving_a_config_imports_no_torch():
    import subprocess

    code = "import sys, nrc_model.configs, nrc_model.eval.configs; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_a_train_config_round_trips_through_its_dict():
    cfg = TrainConfig(shards="s", out="o", preset="small", model={"codebook": {"lam": 2.0}})
    assert resolve_config(dataclasses.asdict(cfg), None) == cfg


SECTIONS = {f.name: f.type for f in dataclasses.fields(ModelConfig)}  # encoder: "EncoderConfig", ...
NUMBERS = ("int", "float", "int | None", "float | None", "tuple[int, int, int]")


def numeric_fields(cls):
    return {f.name: f.type for f in dataclasses.fields(cls) if f.type in NUMBERS}


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_every_number_of_a_model_section_is_checked_finite_and_in_its_stated_range(section, tmp_path):
    import nrc_model.configs as configs
    from nrc_data.run.typed import field_ranges

    cls = getattr(configs, SECTIONS[section])
    numbers = numeric_fields(cls)
    assert numbers and set(numbers) <= set(field_ranges(cls)), set(numbers) - set(field_ranges(cls))
    for name, kind in numbers.items():
        opening, low = field_ranges(cls)[name][:2]
        bad = [float("nan"), float("inf"), -float("inf")] if kind.startswith("float") else []
        if low not in ("-inf",) and low[0].isdigit():  # just past its low end
            bad.append(float(low) - (0 if opening == "(" else 1))
        for value in bad:
            value = [value] * 3 if kind.startswith("tuple") else value if kind.startswith("float") else int(value)
            with pytest.raises(ValueError) as e:
                resolve_config({"out": str(tmp_path), "model": {section: {name: value}}}, None)
            assert f"model config: {section}.{name} must be" in str(e.value) or f"{section}: " in str(e.value), \
                (name, value, str(e.value))


def test_every_number_of_the_train_config_states_its_range_and_nan_is_refused_by_name(tmp_path):
    from nrc_data.run.typed import field_ranges

    numbers = numeric_fields(TrainConfig)
    assert set(numbers) <= set(field_ranges(TrainConfig)), set(numbers) - set(field_ranges(TrainConfig))
    for name, kind in numbers.items():
        if kind.startswith("float"):
            with pytest.raises(ConfigError) as e:
                resolve_config({"out": str(tmp_path), name: float("nan")}, None)
            assert e.value.field == name


@pytest.mark.parametrize("field", ["score_weight", "init_score", "lam", "score_lr"])
def test_nan_in_a_config_file_is_refused_before_anything_runs(field, tmp_path):
    # JSON's NaN (Python writes and reads it): passed validation and stopped at step 1 ("the loss is nan")
    (tmp_path / "c.json").write_text(json.dumps({"model": {"codebook": {field: float("nan")}}}))
    with pytest.raises(ValueError) as e:
        resolve_config({"out": str(tmp_path / "run")}, str(tmp_path / "c.json"))
    assert f"codebook.{field} must be a finite number" in str(e.value) or f"{field} must be positive" in str(e.value)


def test_a_learned_codebook_smaller_than_the_fixed_codes_default_is_taken(tmp_path):
    # a learned codebook does not read fixed_codes (25 by default): max_codes 16 was refused
    cfg = resolve_config({"out": str(tmp_path), "model": {"codebook": {"max_codes": 16}}}, None)
    assert cfg.model["codebook"]["max_codes"] == 16
    with pytest.raises(ValueError, match=r"fixed_codes must be in 1..max_codes \(16\), got 25"):
        resolve_config({"out": str(tmp_path), "model": {"codebook": {"max_codes": 16, "learned_size": False}}}, None)

"""nrc-model's options: defaults and help from the config dataclasses' fields; --help loads no torch."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import click
import pytest

from cli.model import main
from nrc_model.configs import PRESETS, CodebookConfig, RenderConfig, TrainConfig
from nrc_model.eval.configs import AblationConfig, DepthOrderConfig, FeaturesConfig, SegmentConfig, SheetConfig
from nrc_data.run.typed import field_docs

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = {"train": TrainConfig, "segment": SegmentConfig, "depth-order": DepthOrderConfig, "codebook": SheetConfig,
           "export-features": FeaturesConfig, "ablate": AblationConfig}
MODEL_OPTIONS = {"samples": (RenderConfig, "coarse"), "fine_samples": (RenderConfig, "fine"),
                 "fixed_codes": (CodebookConfig, "fixed_codes")}  # train's options of model fields
OWN_HELP = {("train", "fixed_codes"), ("segment", "out"), ("depth-order", "out"), ("codebook", "out"),
            ("export-features", "out")}  # options whose help says more for the command than the field's docstring


def field_options():
    """(command, option, config class, field) for every option of nrc-model that sets a config field."""
    for command, cls in CONFIGS.items():
        names = {f.name for f in dataclasses.fields(cls)}
        for param in main.commands[command].params:
            if isinstance(param, click.Option) and (param.name in names or command == "train" and param.name in MODEL_OPTIONS):
                owner, name = MODEL_OPTIONS.get(param.name, (cls, param.name)) if command == "train" else (cls, param.name)
                yield command, param, owner, name


def test_every_option_of_a_field_takes_its_default_and_help_from_the_field_or_says_what_it_falls_back_to():
    checked = 0
    for command, option, cls, name in field_options():
        field = next(f for f in dataclasses.fields(cls) if f.name == name)
        default = None if field.default is dataclasses.MISSING else field.default
        where = f"{command} {option.opts[0]}"
        if option.default is None and default is not None:  # falls back to a preset or a resumed run
            assert "[default: " in option.help, where
        elif not option.required:
            assert option.default == default, where
        if (command, name) not in OWN_HELP and name in field_docs(cls):
            assert option.help.startswith(field_docs(cls)[name]), where
        checked += 1
    assert checked >= 45  # every command's options: a new one is checked too


def test_train_options_that_fall_back_stay_unset():
    params = {p.name: p for p in main.commands["train"].params}
    for name in ("preset", "steps", "batch_size", "rays", "lr", "device", "seed", "workers", "checkpoint_every",
                 "samples", "fine_samples", "fixed_codes"):
        assert params[name].default is None and "[default: " in params[name].help, name
    assert "the preset's" in params["steps"].help and "--resume" in params["steps"].help


def test_the_preset_docstring_names_every_preset():
    for name in PRESETS:
        assert name in field_docs(TrainConfig)["preset"]


@pytest.mark.parametrize("args", [["--help"], ["train", "--help"], ["ablate", "--help"]])
def test_help_imports_no_torch(args):
    code = ("import sys\nfrom cli.model import main\ntry:\n    main(sys.argv[1:], prog_name='nrc-model')\n"
            "except SystemExit:\n    pass\nprint(sorted(m for m in ('torch', 'nrc_data.loading.dataset') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, check=True)
    assert "Usage: nrc-model" in out.stdout and out.stdout.strip().splitlines()[-1] == "[]", out.stdout

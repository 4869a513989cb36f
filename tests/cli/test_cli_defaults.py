"""The CLI writes no default of its own: every option with one takes it from the library."""

import subprocess
import sys

import click
import pytest

from cli.common import FieldOption, default_of
from cli.data import main as nrc_data
from cli.model import main as nrc_model

UNSET = getattr(click.core, "UNSET", None)  # click 8.2+ marks an option without a default so; 8.1 with None


def options_with_defaults(group: click.Group):
    for name, command in group.commands.items():
        for param in command.params:
            if isinstance(param, click.Option) and not param.is_flag and param.default not in (None, UNSET):
                yield name, param


@pytest.mark.parametrize("command, option", [*options_with_defaults(nrc_data), *options_with_defaults(nrc_model)],
                         ids=lambda x: x if isinstance(x, str) else x.name)
def test_each_default_is_its_library_fields(command, option):
    assert isinstance(option, FieldOption), f"{command} {option.opts[0]} writes its own default"
    owner, name = option.source
    expected = default_of(owner, name)
    assert option.default == (option.as_text(expected) if option.as_text else expected)


def test_a_changed_field_default_reaches_the_option():
    from nrc_data.datasets.shard import ShardConfig
    shard = nrc_data.commands["shard"]
    window = next(p for p in shard.params if p.name == "window")
    assert window.source == (ShardConfig, "window") and window.default == ShardConfig().window


def test_nrc_data_help_imports_no_torch():
    code = ("import sys\nfrom cli.data import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr

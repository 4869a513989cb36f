"""Every integer option of nrc-data and nrc-model has a range with a finite upper bound: a value
past 64 bits is refused naming the option before any work (was an IndexError or OverflowError
traceback: shard --stride, --pairs-per-shard, collect --workers)."""

import signal

import click
import pytest
from click.testing import CliRunner

from cli.data import main as nrc_data
from cli.model import main as nrc_model

HUGE = "99999999999999999999"  # past 64 bits
LIMIT_S = 30  # a refusal takes a moment; a command that took the value would run for ever (train --steps)
SAYS_RANGE = ("must be at most", "must be in ", "is not in the range")  # a library's range, click's

# What a command needs beside the option: its required parameters, by name, from the fixtures
# (a path under tmp_path where it writes), and the settings the option applies with.
REQUIRED = {"dataset": "tiny_dataset", "data": "tiny_dataset", "frames": "tiny_dataset", "pairs": "tiny_pairs",
            "shards": "tiny_pairs", "split_from": "tiny_pairs", "checkpoint": "tiny_checkpoint", "src": "exported",
            "sources": "tiny_dataset"}
ALONG = {("shard", "pairs_per_frame"): ["--pairing", "nearest"], ("preview", "scene"): ["--cameras"]}


def integer_options():
    for cli in (nrc_data, nrc_model):
        for name, command in sorted(cli.commands.items()):
            for param in command.params:
                if isinstance(param, click.Option) and isinstance(param.type, click.types.IntParamType):
                    yield pytest.param(cli, name, param, id=f"{name} {param.opts[0]}")


def required_args(command: click.Command, request, tmp_path) -> list[str]:
    args = []
    for param in command.params:
        if not param.required:
            continue
        if isinstance(param.type, click.Choice):
            value = param.type.choices[0]
        elif param.name in REQUIRED:
            value = request.getfixturevalue(REQUIRED[param.name])
        else:
            value = tmp_path / f"{param.name}.png"  # an output: a folder, or an image (preview's)
        args += [str(value)] if isinstance(param, click.Argument) else [param.opts[0], str(value)]
    return args


def invoke_within(seconds: float, cli, args):
    def too_long(signum, frame):
        raise TimeoutError(f"still running after {seconds} s: the command took the value and went to work")

    previous = signal.signal(signal.SIGALRM, too_long)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        return CliRunner().invoke(cli, args)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("cli, name, option", list(integer_options()))
def test_every_integer_option_refuses_a_value_past_64_bits_naming_it(cli, name, option, request, tmp_path):
    command = cli.commands[name]
    args = [name, *required_args(command, request, tmp_path), *ALONG.get((name, option.name), []),
            option.opts[0], HUGE]
    result = invoke_within(LIMIT_S, cli, args)
    assert result.exit_code == 2 and "Traceback" not in result.output, result.exception or result.output
    assert any(says in result.output for says in SAYS_RANGE), result.output
    field = option.source[1] if hasattr(option, "source") else option.name  # a model override names its field
    assert option.opts[0] in result.output or field in result.output, result.output

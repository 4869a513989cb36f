"""Each option of a config field is written once, bound to its field (cli/common.py's
field_option): its default and help come from the field, and the command passes the values
through to the config (config_from) instead of listing each again in its signature and the
config's constructor."""

import inspect
from dataclasses import dataclass, field

import click
from click.testing import CliRunner

from cli.common import FieldOption, config_from, field_option, in_cli_terms
from cli.data import main as nrc_data
from cli.model import main as nrc_model
from nrc_data.contract.fields import DEFAULT_FIELDS, FIELDS, RECORD, SIDES
from nrc_data.run.executor import ExecutorConfig
from nrc_data.run.typed import field_docs

BOUND = {"collect": nrc_data, "shard": nrc_data, "ingest": nrc_data, "bench-loader": nrc_data, "train": nrc_model}
# options that set no config field (where, how to run and report, train's resume and file)
NOT_FIELDS = {"out", "scene_range", "no_progress", "fmt", "ray_address", "resume", "config_file"}
# options whose help says something the field's docstring cannot: a negated flag's, and train's
# --fixed-codes (which also makes the codebook fixed); and the executor's, which say it per command
OWN_HELP = {"undistort", "no_variation", "fixed_codes"}
NO_HELP = {"fx", "fy", "cx", "cy"}  # as on main: --intrinsics's alternative, four numbers


def test_every_option_of_a_field_is_bound_to_it_takes_its_help_and_the_command_takes_the_values_through():
    checked = 0
    for name, group in BOUND.items():
        command = group.commands[name]
        for param in command.params:
            if not isinstance(param, click.Option) or param.name in NOT_FIELDS:
                continue
            where = f"{name} {param.opts[0]}"
            assert isinstance(param, FieldOption), f"{where} is bound to no field"
            owner, field_name = param.source
            if param.name in NO_HELP:
                assert param.help is None, where
            elif param.name not in OWN_HELP and owner is not ExecutorConfig:
                assert param.help.startswith(field_docs(owner)[field_name]), where
            checked += 1
        kinds = [p.kind for p in inspect.signature(command.callback.__wrapped__).parameters.values()]
        assert inspect.Parameter.VAR_KEYWORD in kinds, f"{name} lists its options in its signature again"
    assert checked >= 60


def test_collect_and_shard_name_the_members_the_field_table_has():
    frame = CliRunner().invoke(nrc_data, ["collect", "--help"], terminal_width=1000).output
    pair = CliRunner().invoke(nrc_data, ["shard", "--help"], terminal_width=1000).output
    written = [FIELDS[name] for name in DEFAULT_FIELDS]  # what they write unless --fields says otherwise
    assert f"(WebDataset: {', '.join([f.members()[0] for f in written] + [RECORD])} per frame)" in frame
    assert ", ".join([f.pair_members(side)[0] for f in written for side in SIDES] + [RECORD]) in pair


@dataclass
class Section:
    depth: int = 1
    """how deep"""


@dataclass
class Settings:
    names: tuple[str, ...] = ("a",)
    """names, given as a,b"""
    rate: float = 0.5
    """a rate"""
    inner: Section = field(default_factory=Section)
    given: bool = False


def test_config_from_builds_the_config_its_sections_and_reads_text_values():
    made = []

    @click.command()
    @field_option(Settings, "names", as_text=",".join, from_text=lambda text: tuple(text.split(",")))
    @field_option(Settings, "rate", "--speed")
    @field_option(Section, "depth")
    @click.option("--other", default=0)
    def command(other, **values):
        made.append(config_from(Settings, values, given=True))

    assert CliRunner().invoke(command, ["--names", "x,y", "--speed", "2", "--depth", "3"]).exit_code == 0
    assert made == [Settings(("x", "y"), 2.0, Section(3), True)]
    assert CliRunner().invoke(command, []).exit_code == 0
    assert made[-1] == Settings(given=True)  # the defaults, written in the dataclasses alone


def test_an_error_naming_a_field_names_the_option_bound_to_it_whatever_its_name():
    ingest = nrc_data.commands["ingest"]
    with click.Context(ingest, info_name="ingest"):
        ctx = click.get_current_context()
        assert in_cli_terms("`gpus_per_task` must be at least 0", ctx) == "--ray-gpus-per-task must be at least 0"
        assert in_cli_terms("`format` and `depth_scale`", ctx) == "--format and --depth-scale"

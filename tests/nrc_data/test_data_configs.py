"""nrc_data's config dataclasses follow the one convention (nrc_data/run/typed.py): every number
states its range in its field's docstring, and a value outside it, or not finite, is refused
naming the field."""

import dataclasses
import math
import typing

import pytest

from nrc_data.datasets.poses import PoseCheckConfig
from nrc_data.datasets.shard import ShardConfig
from nrc_data.run.errors import ConfigError
from nrc_data.run.executor import ExecutorConfig
from nrc_data.run.typed import _bound, field_ranges
from nrc_data.sim.planner import PlannerConfig
from nrc_data.sources.collect import CollectConfig
from nrc_data.sources.imports import IngestOptions

CONFIGS = (ShardConfig, CollectConfig, PlannerConfig, IngestOptions, ExecutorConfig, PoseCheckConfig)
# numbers whose range another check owns: the field of view (intrinsics_from_fov), a camera
# (check_pinhole), a size given as WxH (parse_size)
OTHERS = {(CollectConfig, "fov"), (IngestOptions, "fov"), (IngestOptions, "resize"),
          *((IngestOptions, name) for name in ("fx", "fy", "cx", "cy"))}
STATED_BY = {(IngestOptions, name): CollectConfig for name in ("videos_per_scene", "actions", "resolution", "seed")}


def numbers(cls):
    """(name, number type, is a tuple) of each numeric field of ``cls``."""
    for name, kind in typing.get_type_hints(cls).items():
        args = [a for a in typing.get_args(kind) if a is not type(None)] or [kind]
        inner = typing.get_args(args[0]) if typing.get_origin(args[0]) is tuple else ()
        kind = inner[0] if inner else args[0]
        if kind in (int, float):
            yield name, kind, bool(inner)


def past_the_ends(cls, name, kind):
    """Values just outside the stated range of field ``name`` (of ``cls``, or of the config that
    states it for ``cls``), and for a float NaN and inf."""
    cls = STATED_BY.get((cls, name), cls)
    stated, default = field_ranges(cls)[name], cls()
    low, high = (_bound(default, b)[0] for b in (stated.low, stated.high))
    step = 1 if kind is int else 1e-9 * max(1.0, abs(low) if math.isfinite(low) else 1.0)
    bad = [float("nan"), float("inf")] if kind is float else []
    if math.isfinite(low):
        bad.append(low if stated.opening == "(" else kind(low - step) if kind is int else low - step)
    if math.isfinite(high):
        bad.append(high if stated.closing == ")" else high + step)
    return bad


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda cls: cls.__name__)
def test_every_number_states_its_range_and_a_value_past_it_is_refused_naming_the_field(cls):
    fields = list(numbers(cls))
    assert fields
    for name, kind, is_tuple in fields:
        if (cls, name) in OTHERS:
            continue
        assert name in field_ranges(STATED_BY.get((cls, name), cls)), f"{cls.__name__}.{name} states no range"
        for value in past_the_ends(cls, name, kind):
            with pytest.raises(ConfigError) as e:
                cls(**{name: (value,) if is_tuple else value})
            assert e.value.field == name and "must be" in e.value.message, (name, value, str(e.value))


def test_the_ends_of_a_range_are_in_it_and_the_cli_wording_of_a_bound_is_kept():
    ShardConfig(window=1_000_000, max_angle=180.0, min_covisibility=0.0, seed=2**63 - 1)
    with pytest.raises(ConfigError) as e:
        ShardConfig(stride=1_000_001)
    assert str(e.value) == "`stride` must be at most 1000000 (frames per video), got 1000001"
    with pytest.raises(ConfigError, match=r"^`seed` must be at most 9223372036854775807, got 9223372036854775808$"):
        ShardConfig(seed=2**63)  # judged exactly: as a float, the bound is 2**63
    with pytest.raises(ConfigError, match=r"^`videos_per_scene` must be at most 100 \(keys hold 2 digits\), got 101$"):
        CollectConfig(videos_per_scene=101)


def test_the_checks_a_range_cannot_say_stay():
    with pytest.raises(ConfigError, match="rotate_step.*must divide 360"):
        PlannerConfig(rotate_step=50.0)
    with pytest.raises(ConfigError, match="exceeds the 6 ordered pairs of a window of 3"):
        ShardConfig(window=3, pairs_per_window=7)
    with pytest.raises(ValueError, match="field of view"):
        CollectConfig(fov=180.0)
    assert dataclasses.fields(ExecutorConfig)  # and the executor's combinations: tests/nrc_data/run/test_executor.py

"""nrc_model/eval/configs.py (named apart from nrc_model/configs.py's tests): the evaluation
settings' checks name their fields, every number within the range its docstring states; the
command line's protocol choices are the protocol module's."""

import dataclasses

import pytest

from nrc_data.run.errors import ConfigError
from nrc_model.eval import protocol
from nrc_model.eval.configs import (
    PROTOCOLS,
    AblationConfig,
    DepthOrderConfig,
    FeaturesConfig,
    SegmentConfig,
    SheetConfig,
)


def test_the_protocols_are_the_protocol_modules():
    assert PROTOCOLS == protocol.PROTOCOLS


@pytest.mark.parametrize("make, field, message", [
    (lambda: DepthOrderConfig("c", "f", "o", pairs=0), "pairs", "must be at least 1, got 0"),
    (lambda: DepthOrderConfig("c", "f", "o", stride=-1), "stride", "must be at least 1, got -1"),
    (lambda: FeaturesConfig("c", "f", "o", grid=0), "grid", "must be at least 1, got 0"),
    (lambda: AblationConfig("s", "f", "p", "o", steps=0), "steps", "must be at least 1, got 0"),
    (lambda: AblationConfig("s", "f", "p", "o", minutes=float("nan")), "minutes",
     "must be a finite number (positive), got nan"),
    (lambda: AblationConfig("s", "f", "p", "o", minutes=0.0), "minutes", "must be positive, got 0.0"),
    (lambda: SegmentConfig("c", "f", "o", seed=-1), "seed", "must be at least 0, got -1"),  # was numpy's error
    (lambda: SegmentConfig("c", "f", "o", kmeans_samples=0), "kmeans_samples", "must be at least 1, got 0"),
    (lambda: SheetConfig("c", "f", "o", tile=0), "tile", "must be at least 1, got 0"),
])
def test_settings_out_of_range_name_their_field(make, field, message):
    with pytest.raises(ConfigError) as e:
        make()
    assert (e.value.field, e.value.message) == (field, message)


def test_two_budgets_are_refused_and_the_codebook_sheet_reads_64_frames():
    with pytest.raises(ValueError, match="steps and minutes are two budgets"):
        AblationConfig("s", "f", "p", "o", steps=2, minutes=1.0)
    assert SheetConfig("c", "f", "o").max_frames == 64


REQUIRED = {"checkpoint": "c", "frames": "f", "out": "o", "shards": "s", "split_from": "p"}


@pytest.mark.parametrize("cls", [SegmentConfig, DepthOrderConfig, SheetConfig, FeaturesConfig, AblationConfig])
def test_every_number_states_its_range_and_a_value_past_its_low_end_is_refused_naming_it(cls):
    from nrc_data.run.typed import field_ranges

    required = {f.name: REQUIRED[f.name] for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
    numbers = {f.name: f.type for f in dataclasses.fields(cls) if f.type in ("int", "float", "int | None", "float | None")}
    assert numbers and set(numbers) <= set(field_ranges(cls)), set(numbers) - set(field_ranges(cls))
    for name, kind in numbers.items():
        opening, low = field_ranges(cls)[name][:2]
        below = float(low) - (0 if opening == "(" else 1)
        with pytest.raises(ConfigError) as e:
            cls(**required, **{name: below if "float" in kind else int(below)})
        assert e.value.field == name
        if "float" in kind:
            with pytest.raises(ConfigError, match="must be a finite number"):
                cls(**required, **{name: float("nan")})

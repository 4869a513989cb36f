"""nrc_model/eval/configs.py (named apart from nrc_model/configs.py's tests): the evaluation
settings' checks name their fields; the command line's protocol choices are the protocol module's."""

import pytest

from nrc_data.run.errors import ConfigError
from nrc_model.eval import protocol
from nrc_model.eval.configs import PROTOCOLS, AblationConfig, DepthOrderConfig, FeaturesConfig, SheetConfig


def test_the_protocols_are_the_protocol_modules():
    assert PROTOCOLS == protocol.PROTOCOLS


@pytest.mark.parametrize("make, field, message", [
    (lambda: DepthOrderConfig("c", "f", "o", pairs=0), "pairs", "must be at least 1, got 0"),
    (lambda: DepthOrderConfig("c", "f", "o", stride=-1), "stride", "must be at least 1, got -1"),
    (lambda: FeaturesConfig("c", "f", "o", grid=0), "grid", "must be at least 1, got 0"),
    (lambda: AblationConfig("s", "f", "p", "o", steps=0), "steps", "must be at least 1, got 0"),
    (lambda: AblationConfig("s", "f", "p", "o", minutes=float("nan")), "minutes", "must be a positive number, got nan"),
])
def test_settings_out_of_range_name_their_field(make, field, message):
    with pytest.raises(ConfigError) as e:
        make()
    assert (e.value.field, e.value.message) == (field, message)


def test_two_budgets_are_refused_and_the_codebook_sheet_reads_64_frames():
    with pytest.raises(ValueError, match="steps and minutes are two budgets"):
        AblationConfig("s", "f", "p", "o", steps=2, minutes=1.0)
    assert SheetConfig("c", "f", "o").max_frames == 64

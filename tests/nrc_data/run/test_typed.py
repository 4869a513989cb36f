"""nrc_data/run/typed.py: dataclasses from dicts, types and keys checked; field docstrings; numbers
within the ranges their docstrings state."""

from dataclasses import dataclass, field

import pytest

from nrc_data.run.errors import ConfigError
from nrc_data.run.typed import check_range, check_ranges, field_docs, field_ranges, from_dict, type_name


@dataclass
class Inner:
    width: int = 1
    """channels"""
    blocks: tuple[int, int] = (1, 1)


@dataclass
class Outer:
    name: str = "x"
    """a name,
    on two lines"""
    rate: float = 0.5
    limit: int | None = None
    """at most this many"""
    flag: bool = False
    extra: dict = field(default_factory=dict)
    inner: Inner = field(default_factory=Inner)


@dataclass
class Derived(Outer):
    rate: float = 2.0
    """its own rate"""


def test_values_of_the_right_type_build_the_dataclass_and_json_lists_become_tuples():
    got = from_dict(Outer, {"name": "a", "rate": 1, "limit": 3, "flag": True, "extra": {"k": 1},
                            "inner": {"width": 4, "blocks": [2, 3]}}, "f.json")
    assert got == Outer("a", 1, 3, True, {"k": 1}, Inner(4, (2, 3)))
    assert type(got.rate) is int  # kept as given: a float field takes an int unconverted
    assert from_dict(Outer, {"limit": None}, "f.json").limit is None
    assert from_dict(Outer, {}, "f.json") == Outer()


@pytest.mark.parametrize("values, says", [
    ({"rate": "1"}, "f.json: rate must be float, got '1'"),
    ({"limit": 1.5}, "f.json: limit must be int | None, got 1.5"),
    ({"limit": True}, "f.json: limit must be int | None, got True"),  # a bool is no int here
    ({"name": None}, "f.json: name must be str, got None"),
    ({"flag": 1}, "f.json: flag must be bool, got 1"),
    ({"extra": []}, "f.json: extra must be dict, got []"),
    ({"inner": {"width": "8"}}, "f.json: inner.width must be int, got '8'"),
    ({"inner": {"blocks": [1, 2, 3]}}, "f.json: inner.blocks must be tuple[int, int], got [1, 2, 3]"),
    ({"inner": {"blocks": [1, "2"]}}, "f.json: inner.blocks must be tuple[int, int], got [1, '2']"),
    ({"inner": 5}, "f.json: inner must be an object, got 5"),
    ({"nmae": "a", "zz": 1}, "f.json: unknown keys ['nmae', 'zz']"),
    ({"inner": {"depth": 3}}, "f.json: unknown inner fields ['depth']"),
])
def test_a_wrong_type_or_an_unknown_key_is_refused_naming_where_and_the_key(values, says):
    with pytest.raises(ValueError) as e:
        from_dict(Outer, values, "f.json")
    assert str(e.value) == says


def test_type_names_read_as_written():
    assert [type_name(t) for t in (int, str, int | None, tuple[int, int, int])] == \
        ["int", "str", "int | None", "tuple[int, int, int]"]


def test_field_docs_are_the_strings_below_the_fields_on_one_line_and_inherited():
    assert field_docs(Outer) == {"name": "a name, on two lines", "limit": "at most this many"}
    assert field_docs(Derived) == {"name": "a name, on two lines", "limit": "at most this many", "rate": "its own rate"}


@dataclass
class Ranged:
    count: int = 1
    """how many; in [1, inf)"""
    rate: float = 0.5
    """a share; in (0, 1]"""
    low: float = 0.0
    """where it starts; in [0, high)"""
    high: float = 2.0
    """where it ends; in (low, inf)"""
    sizes: tuple[int, int] = (1, 1)
    """each in [1, 16]"""
    anything: float = 0.0
    """any finite number; in (-inf, inf)"""
    limit: int | None = None
    """at most this many; in [1, inf)"""

    def __post_init__(self):
        check_ranges(self)


@pytest.mark.parametrize("values, field, message", [
    ({"count": 0}, "count", "must be at least 1, got 0"),
    ({"rate": 0.0}, "rate", "must be positive, got 0.0"),  # the bound it is past
    ({"rate": 1.5}, "rate", "must be at most 1, got 1.5"),
    ({"rate": float("nan")}, "rate", "must be a finite number (in (0, 1]), got nan"),
    ({"low": 2.0}, "low", "must be less than high, got 2.0"),  # a bound named by another field
    ({"sizes": (1, 17)}, "sizes", "must be each at most 16, got (1, 17)"),
    ({"anything": float("inf")}, "anything", "must be a finite number, got inf"),
    ({"limit": 0}, "limit", "must be at least 1, got 0"),
])
def test_a_number_outside_the_range_its_docstring_states_is_a_config_error_naming_it(values, field, message):
    with pytest.raises(ConfigError) as e:
        Ranged(**values)
    assert (e.value.field, e.value.message) == (field, message)
    assert Ranged(rate=1.0, low=1.5, sizes=(16, 1), anything=-1e300).rate == 1.0  # the ends the brackets include


def test_an_integer_past_a_floats_range_is_judged_exactly_not_a_traceback():
    huge = 10**400  # math.isfinite(huge) raised OverflowError: `--batch-size 1000...0` was a traceback
    assert Ranged(count=huge, limit=huge).count == huge
    with pytest.raises(ConfigError) as e:
        Ranged(sizes=(1, huge))
    assert (e.value.field, e.value.message) == ("sizes", f"must be each at most 16, got (1, {huge})")


def test_field_ranges_read_the_docstrings_and_a_nested_sections_range_names_its_path():
    assert field_ranges(Ranged)["rate"] == ("(", "0", "1", "]", None) and "name" not in field_ranges(Outer)

    @dataclass
    class Holder:
        inner: Ranged = field(default_factory=Ranged)

    with pytest.raises(ValueError) as e:
        from_dict(Holder, {"inner": {"rate": float("nan")}}, "f.json")
    assert str(e.value) == "f.json: inner.rate must be a finite number (in (0, 1]), got nan"


LIMIT = 100  # a bound a docstring names by this constant's name


@dataclass
class Noted:
    count: int = 1
    """how many

    in [1, LIMIT] (keys hold 2 digits): said after a blank line, so not part of the help"""
    share: float = 0.5
    """a share; in [0, 1] (of the whole)"""


def test_a_docstrings_first_paragraph_is_the_help_and_its_range_may_follow_it():
    assert field_docs(Noted) == {"count": "how many", "share": "a share; in [0, 1] (of the whole)"}
    assert field_ranges(Noted)["count"] == ("[", "1", "LIMIT", "]", "keys hold 2 digits")


@pytest.mark.parametrize("values, field, message", [
    ({"count": 101}, "count", "must be at most 100 (keys hold 2 digits), got 101"),  # the constant by its value
    ({"count": 0}, "count", "must be at least 1, got 0"),  # the reason goes with the upper bound
    ({"share": 1.5}, "share", "must be at most 1 (of the whole), got 1.5"),
])
def test_a_bound_may_be_a_constant_of_the_module_and_a_reason_is_said_with_the_upper_bound(values, field, message):
    with pytest.raises(ConfigError) as e:
        check_ranges(Noted(**values))
    assert (e.value.field, e.value.message) == (field, message)
    check_ranges(Noted(count=100))


def test_a_bound_named_by_a_constant_is_judged_exactly_past_a_floats_precision():
    @dataclass
    class Seeded:
        seed: int = 0
        """in [0, SEED_LIMIT]"""

    globals()["SEED_LIMIT"] = 2**63 - 1  # as a float, 2**63: a seed of 2**63 would pass
    try:
        check_ranges(Seeded(2**63 - 1))
        with pytest.raises(ConfigError, match=f"must be at most {2**63 - 1}, got {2**63}"):
            check_ranges(Seeded(2**63))
    finally:
        del globals()["SEED_LIMIT"]


def test_check_range_says_an_integer_parameter_out_of_its_range_as_a_docstring_range_is():
    check_range("n", 5, 1, 5)
    with pytest.raises(ConfigError) as e:
        check_range("n", 6, 1, 5, "a reason")
    assert str(e.value) == "`n` must be at most 5 (a reason), got 6"
    with pytest.raises(ConfigError, match="^`n` must be at least 1, got 0$"):
        check_range("n", 0, 1, 5, "a reason")

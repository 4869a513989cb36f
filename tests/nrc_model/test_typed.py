"""nrc_model/typed.py: dataclasses from dicts, types and keys checked; field docstrings."""

from dataclasses import dataclass, field

import pytest

from nrc_model.typed import field_docs, from_dict, type_name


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

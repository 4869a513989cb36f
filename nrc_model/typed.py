"""Config dataclasses from JSON-like dicts (a --config file, a checkpoint's model_config), and
their fields' docstrings (the command line's help). Imports no torch.

``from_dict`` refuses keys the dataclass does not have, checks every value against its field's
annotation (``int``, ``float`` (an int will do), ``str``, ``bool``, ``dict``, ``X | None``,
``tuple[int, int, int]``, from a JSON list too) and builds nested config sections the same
way; the dataclass's own ``__post_init__`` then checks ranges, every number finite and within
the range its field's docstring states (``check_ranges``) after what it checks itself.

A numeric field's docstring states its range as an interval, ``in [1, inf)``, ``in (0, 1]``,
``each in [1, inf)`` for a tuple's members; a bound is a number, ``inf``, or the name of
another field of the dataclass (``in [1, max_codes]``).
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import re
import textwrap
import types
import typing

from nrc_data.run.errors import ConfigError


def from_dict(cls: type, values: dict, where: str, section: str = ""):
    """``cls(**values)`` with ``values``' keys and types checked; ValueError naming ``where``
    (what the values came from) and the key (``section.key`` in a nested section)."""
    if not isinstance(values, dict):
        raise ValueError(f"{where}: {section or cls.__name__} must be an object, got {values!r}")
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"{where}: unknown {section + ' fields' if section else 'keys'} {unknown}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in values.items():
        kind, path = hints[name], f"{section}.{name}" if section else name
        if dataclasses.is_dataclass(kind) and not isinstance(value, kind):
            kwargs[name] = from_dict(kind, value, where, path)
        else:
            kwargs[name] = _checked(value, kind, where, path)
    try:
        return cls(**kwargs)
    except ConfigError as e:  # a nested section's range: named with its path and where it came from
        if not section:
            raise
        raise ValueError(f"{where}: {section}.{e.field} {e.message}") from None


def _checked(value, kind, where: str, path: str):
    """``value`` as a value of annotation ``kind`` (a JSON list as a tuple), or ValueError."""
    ok, converted = _matches(value, kind)
    if not ok:
        raise ValueError(f"{where}: {path} must be {type_name(kind)}, got {value!r}")
    return converted


def _matches(value, kind) -> tuple[bool, object]:
    """(does ``value`` fit annotation ``kind``, the value as it is kept)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        for member in args:
            ok, converted = _matches(value, member)
            if ok:
                return True, converted
        return False, value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False, value
        members = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        if len(members) != len(value):
            return False, value
        checked = [_matches(v, m) for v, m in zip(value, members)]
        return all(ok for ok, _ in checked), tuple(v for _, v in checked)
    if kind is type(None):
        return value is None, value
    if isinstance(value, bool) and kind is not bool:  # True is an int to Python, not to a config
        return False, value
    allowed = (int, float) if kind is float else origin or kind
    return isinstance(value, allowed), value


def type_name(kind) -> str:
    """An annotation as written: ``int``, ``str | None``, ``tuple[int, int, int]``."""
    return kind.__name__ if isinstance(kind, type) and not typing.get_args(kind) else str(kind).replace("NoneType", "None")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's docstring (the string literal below it), on one line, by field name;
    fields of base dataclasses too (a field redefined below takes its own)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


# "in [a, b]", "in (a, b)", ...: a field's range as its docstring states it
_RANGE = re.compile(r"\bin ([\[(])\s*(-?\w[\w.+-]*)\s*,\s*(-?\w[\w.+-]*)\s*([\])])")


@functools.cache
def field_ranges(cls: type) -> dict[str, tuple[str, str, str, str]]:
    """(opening bracket, low, high, closing bracket) of each field whose docstring states a
    range, by field name."""
    return {name: match.groups() for name, doc in field_docs(cls).items() if (match := _RANGE.search(doc))}


def range_problem(config, name: str) -> str | None:
    """What is wrong with field ``name`` of the dataclass instance ``config``, a number (or a
    tuple of numbers), against the range its docstring states ("must be at least 1, got 0",
    "must be a finite number (positive), got nan"); None where nothing is (None, where the
    field allows it, is in range)."""
    value = getattr(config, name)
    values = value if isinstance(value, tuple) else (value,)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values) or not values:
        return None
    each = "each " if isinstance(value, tuple) else ""
    stated = field_ranges(type(config)).get(name)
    words = "" if stated is None else _in_words(*stated)
    if not all(_finite(v) for v in values):
        return f"must be {each}a finite number{f' ({words})' if words else ''}, got {value!r}"
    if stated is None:
        return None
    opening, low, high, closing = stated
    lo, hi = (_bound(config, b) for b in (low, high))
    if any(v < lo or (opening == "(" and v == lo) for v in values):
        return f"must be {each}{_low_in_words(opening, low)}, got {value!r}"
    if any(v > hi or (closing == ")" and v == hi) for v in values):
        return f"must be {each}{'at most' if closing == ']' else 'less than'} {high}, got {value!r}"
    return None


def _in_words(opening: str, low: str, high: str, closing: str) -> str:
    """A stated range as a message says it: "at least 1", "positive", "in [0, 180]"; "" for
    any finite number."""
    if high == "inf" and low == "-inf":
        return ""
    if high == "inf":
        return _low_in_words(opening, low)
    return f"in {opening}{low}, {high}{closing}"


def _low_in_words(opening: str, low: str) -> str:
    """A range's lower bound as a message says it: "at least 1", "positive", "more than 2"."""
    return f"at least {low}" if opening == "[" else "positive" if low == "0" else f"more than {low}"


def _bound(config, text: str) -> float:
    """A range's bound: a number, inf, or the value of another field."""
    try:
        return float(text)
    except ValueError:
        return float(getattr(config, text))


def check_ranges(config) -> None:
    """ConfigError for the first number of ``config`` (a dataclass instance) that is not finite,
    then for the first that lies outside the range its docstring states (a range bounded by
    another field, near's far, is judged once that field is finite); a config's
    ``__post_init__`` calls it."""
    names = [f.name for f in dataclasses.fields(config)]
    for name in sorted(names, key=lambda name: _finite(getattr(config, name))):  # the non-finite first
        problem = range_problem(config, name)
        if problem:
            raise ConfigError(name, problem)


def _finite(value) -> bool:
    """False for a number (or a tuple holding one) that is NaN or infinite; True otherwise."""
    values = value if isinstance(value, tuple) else (value,)
    return all(not isinstance(v, float) or math.isfinite(v) for v in values)

"""The one convention of every config dataclass of nrc_data and nrc_model: each field's
docstring says what it is and states its range, ``check_ranges`` checks every number against
it, and errors name the field (the command line names its option). Also config dataclasses
from JSON-like dicts (a --config file, a checkpoint's model_config). Imports no torch.

A field's docstring is the string literal below it. Its first paragraph is the field's help
(the command line's, for an option bound to the field); what follows a blank line is for the
reader of the code alone. A numeric field's docstring states its range anywhere in it, as an
interval: ``in [1, inf)``, ``in (0, 1]``, ``each in [1, inf)`` for a tuple's members; a bound
is a number, ``inf``, the name of another field of the dataclass (``in [1, max_codes]``) or of
a constant of the dataclass's module (``in [1, MAX_VIDEOS]``, said by its value). A reason in
parentheses may follow, said with the upper bound: ``in [1, MAX_VIDEOS] (keys hold 2 digits)``
gives "must be at most 100 (keys hold 2 digits), got 101".

``check_ranges`` refuses a number that is not finite or outside its stated range (a config's
``__post_init__`` calls it, before what a range cannot say); ``check_range`` is the same check
of one integer that is not a field (a function's parameter). ``from_dict`` refuses keys the
dataclass does not have, checks every value against its field's annotation (``int``,
``float`` (an int will do), ``str``, ``bool``, ``dict``, ``X | None``, ``tuple[int, int, int]``,
from a JSON list too) and builds nested config sections the same way.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import re
import sys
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
def field_docstrings(cls: type) -> dict[str, str]:
    """Each field's whole docstring (the string literal below it), by field name; fields of base
    dataclasses too (a field redefined below takes its own)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[node.target.id] = after.value.value
    return docs


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's help: its docstring's first paragraph, on one line, by field name."""
    return {name: " ".join(_PARAGRAPH.split(doc, maxsplit=1)[0].split()) for name, doc in field_docstrings(cls).items()}


_PARAGRAPH = re.compile(r"\n\s*\n")  # a blank line
# "in [a, b]", "in (a, b) (why)", ...: a field's range as its docstring states it
_RANGE = re.compile(r"\bin ([\[(])\s*(-?\w[\w.+-]*)\s*,\s*(-?\w[\w.+-]*)\s*([\])])(?: \(([^()]+)\))?")


class Range(typing.NamedTuple):
    """An interval as a docstring states it: its brackets, its bounds as written, and why the
    upper bound is where it is (or None)."""

    opening: str
    low: str
    high: str
    closing: str
    why: str | None = None


@functools.cache
def field_ranges(cls: type) -> dict[str, Range]:
    """The Range of each field whose docstring states one, by field name."""
    return {name: Range(*match.groups()) for name, doc in field_docstrings(cls).items()
            if (match := _RANGE.search(" ".join(doc.split())))}


def range_problem(config, name: str) -> str | None:
    """What is wrong with field ``name`` of the dataclass instance ``config``, a number (or a
    tuple of numbers), against the range its docstring states ("must be at least 1, got 0",
    "must be a finite number (positive), got nan"); None where nothing is (None, where the
    field allows it, is in range)."""
    value = getattr(config, name)
    stated = field_ranges(type(config)).get(name)
    if stated is None:
        return _problem(value, None, None, None)
    (low, low_said), (high, high_said) = (_bound(config, b) for b in (stated.low, stated.high))
    return _problem(value, stated._replace(low=low_said, high=high_said), low, high)


def check_range(field: str, value: int, low: int, high: int, why: str = "") -> None:
    """ConfigError unless ``low <= value <= high`` ("must be at most 100 (why), got 101"): the
    range of an integer that is no field of a config (a function's parameter), said as a
    docstring's range is."""
    problem = _problem(value, Range("[", str(low), str(high), "]", why or None), low, high)
    if problem:
        raise ConfigError(field, problem)


def _problem(value, stated: Range | None, low, high) -> str | None:
    """What is wrong with the number (or tuple of numbers) ``value`` against the range ``stated``
    (its bounds as said, ``low`` and ``high`` their values), or with no range stated, unless it
    is finite; None where nothing is, or where ``value`` is no number."""
    values = value if isinstance(value, tuple) else (value,)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values) or not values:
        return None
    each = "each " if isinstance(value, tuple) else ""
    words = "" if stated is None else _in_words(stated)
    if not all(_finite(v) for v in values):
        return f"must be {each}a finite number{f' ({words})' if words else ''}, got {value!r}"
    if stated is None:
        return None
    if any(v < low or (stated.opening == "(" and v == low) for v in values):
        return f"must be {each}{_low_in_words(stated.opening, stated.low)}, got {value!r}"
    if any(v > high or (stated.closing == ")" and v == high) for v in values):
        why = f" ({stated.why})" if stated.why else ""
        return f"must be {each}{'at most' if stated.closing == ']' else 'less than'} {stated.high}{why}, got {value!r}"
    return None


def _in_words(stated: Range) -> str:
    """A stated range as a message says it: "at least 1", "positive", "in [0, 180]"; "" for
    any finite number."""
    if stated.high == "inf" and stated.low == "-inf":
        return ""
    if stated.high == "inf":
        return _low_in_words(stated.opening, stated.low)
    return f"in {stated.opening}{stated.low}, {stated.high}{stated.closing}"


def _low_in_words(opening: str, low: str) -> str:
    """A range's lower bound as a message says it: "at least 1", "positive", "more than 2"."""
    return f"at least {low}" if opening == "[" else "positive" if low == "0" else f"more than {low}"


def _bound(config, text: str) -> tuple[object, str]:
    """A range's bound as (its value, as a message says it): a number (an integer exactly) or inf
    as written; another field's value, by the field's name; a constant of the config's module,
    by its value."""
    for number in (int, float):
        try:
            return number(text), text
        except ValueError:
            pass
    if text in {f.name for f in dataclasses.fields(config)}:
        return getattr(config, text), text
    value = getattr(sys.modules[type(config).__module__], text)
    return value, str(value)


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

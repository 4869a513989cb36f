"""Config dataclasses from JSON-like dicts (a --config file, a checkpoint's model_config), and
their fields' docstrings (the command line's help). Imports no torch.

``from_dict`` refuses keys the dataclass does not have, checks every value against its field's
annotation (``int``, ``float`` (an int will do), ``str``, ``bool``, ``dict``, ``X | None``,
``tuple[int, int, int]``, from a JSON list too) and builds nested config sections the same
way; the dataclass's own ``__post_init__`` then checks ranges.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
import types
import typing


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
    return cls(**kwargs)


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

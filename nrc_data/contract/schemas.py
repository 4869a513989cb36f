"""Load the contract's schemas (shipped in the ``schemas`` package) and validate against them."""

from __future__ import annotations

import functools
import json
import reprlib
from importlib import resources
from typing import Iterable

import jsonschema
import pyarrow as pa
from referencing import Registry, Resource

from .fields import FIELDS, POSED, field_of_member

SCHEMA_FILES = ("frame.schema.json", "pair.schema.json", "manifest.schema.json")


class SchemaError(ValueError):
    """A record or manifest that does not follow its schema."""


def _read(name: str) -> dict:
    return json.loads(resources.files("schemas").joinpath(name).read_text())


@functools.cache
def _registry() -> Registry:
    resources_ = []
    for name in SCHEMA_FILES:
        doc = _read(name)
        resources_.append((doc["$id"], Resource.from_contents(doc)))
    return Registry().with_resources(resources_)


@functools.cache
def _validator(name: str, pointer: str = "") -> jsonschema.protocols.Validator:
    """The validator of schema file ``name``, or of its part at JSON ``pointer`` (#/$defs/x)."""
    doc = _read(name)
    cls = jsonschema.validators.validator_for(doc)
    cls.check_schema(doc)
    return cls({"$ref": doc["$id"] + pointer} if pointer else doc, registry=_registry())


# Schemas whose top level is a oneOf told apart by one field: a record is checked against the
# branch its field names, so that an error is that branch's (best_match cannot tell failed
# branches apart, and reported the whole record, printed, as matching none).
_BRANCHES = {"manifest": ("kind", {"frames": "#/$defs/frames", "pairs": "#/$defs/pairs"})}

_SHORT = reprlib.Repr()  # values in messages: a bad field may hold a whole manifest
_SHORT.maxstring = _SHORT.maxother = 40
_SHORT.maxlist = _SHORT.maxdict = 3
_SHORT.maxlevel = 2


def validate(record: dict, schema: str, where: str = "record") -> None:
    """Raise SchemaError (one short line: ``where``, the JSON path of the bad field, the reason)
    unless ``record`` follows ``schema``.

    ``schema`` is one of "frame", "pair", "manifest".
    """
    name, pointer = f"{schema}.schema.json", ""
    if schema in _BRANCHES and isinstance(record, dict):
        field, branches = _BRANCHES[schema]
        if record.get(field) not in branches:
            raise SchemaError(f"{where}: not a valid {schema} record: at {field}: must be "
                              f"{' or '.join(map(repr, branches))}, got {_SHORT.repr(record.get(field))}")
        pointer = branches[record[field]]
    error = jsonschema.exceptions.best_match(_validator(name, pointer).iter_errors(record))
    if error is not None:
        path = "/".join(str(p) for p in error.absolute_path) or "(top level)"
        raise SchemaError(f"{where}: not a valid {schema} record: at {path}: {_reason(error)}")


def _reason(error: jsonschema.ValidationError) -> str:
    """jsonschema's message with the offending value shortened (messages start with its repr)."""
    message, full = error.message, repr(error.instance)
    if message.startswith(full):
        message = _SHORT.repr(error.instance) + message[len(full):]
    return message if len(message) <= 120 else message[:117] + "..."


_ARROW_TYPES = {
    "bool": pa.bool_(),
    "string": pa.string(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "float32[16]": pa.list_(pa.float32(), 16),
}


def index_schema(kind: str, held: Iterable[str] = ()) -> pa.Schema:
    """Arrow schema of the Parquet index of a "frames" or "pairs" dataset whose frames hold the
    opt-in fields ``held`` (field names; and POSED where some frame has no pose): their columns
    are in it, the other optional columns not (schema 1's fields' columns are in every index)."""
    return _index_schema(kind, tuple(sorted(set(held))))


@functools.cache
def _index_schema(kind: str, held: tuple[str, ...]) -> pa.Schema:
    columns = [c for c in _read("index.arrow.json")[kind] if not c.get("optional") or _owner(c["name"]) in held]
    return pa.schema(
        [pa.field(c["name"], _ARROW_TYPES[c["type"]], nullable=c.get("nullable", False)) for c in columns]
    )


def _field_name(column: str) -> str | None:
    """The frame field whose offset or size ``column`` is (``tgt_depth_size``: depth), or None."""
    field = field_of_member(column.removesuffix("_offset").removesuffix("_size"))
    return None if field is None else field.name


def _owner(column: str) -> str:
    """What an optional index column is held for: its frame field's name, or its own (POSED)."""
    return _field_name(column) or column


def held_fields(schema: pa.Schema) -> tuple[str, ...]:
    """The opt-in fields whose columns an index schema has, and POSED where it has that column."""
    fields = tuple(name for name, f in FIELDS.items() if f.opt_in
                   and any(_field_name(column) == name for column in schema.names))
    return fields + ((POSED,) if POSED in schema.names else ())


def check_index_schema(table_schema: pa.Schema, kind: str, where: str) -> None:
    """Raise SchemaError unless a Parquet table's schema is the contract's index schema (for the
    opt-in fields whose columns it has)."""
    expected = index_schema(kind, held_fields(table_schema))
    for field in expected:
        if field.name not in table_schema.names:
            raise SchemaError(f"{where}: index lacks column '{field.name}'")
        got = table_schema.field(field.name).type
        if got != field.type:
            raise SchemaError(f"{where}: index column '{field.name}' is {got}, expected {field.type}")

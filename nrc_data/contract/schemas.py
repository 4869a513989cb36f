"""Load the contract's schemas (shipped in the ``schemas`` package) and validate against them."""

from __future__ import annotations

import functools
import json
import reprlib
from importlib import resources

import jsonschema
import pyarrow as pa
from referencing import Registry, Resource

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
    "string": pa.string(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "float32[16]": pa.list_(pa.float32(), 16),
}


@functools.cache
def index_schema(kind: str) -> pa.Schema:
    """Arrow schema of the Parquet index of a "frames" or "pairs" dataset."""
    columns = _read("index.arrow.json")[kind]
    return pa.schema(
        [pa.field(c["name"], _ARROW_TYPES[c["type"]], nullable=c.get("nullable", False)) for c in columns]
    )


def check_index_schema(table_schema: pa.Schema, kind: str, where: str) -> None:
    """Raise SchemaError unless a Parquet table's schema is the contract's index schema."""
    expected = index_schema(kind)
    for field in expected:
        if field.name not in table_schema.names:
            raise SchemaError(f"{where}: index lacks column '{field.name}'")
        got = table_schema.field(field.name).type
        if got != field.type:
            raise SchemaError(f"{where}: index column '{field.name}' is {got}, expected {field.type}")

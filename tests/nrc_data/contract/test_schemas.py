"""Records and manifests are checked against the contract's schemas."""

import copy
import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import read_field

from nrc_data.contract import schemas


def first_record(root):
    row = pq.read_table(root / "frames.parquet").slice(0, 1).to_pylist()[0]
    return json.loads(read_field(root, row, "json"))


def test_collected_records_and_manifest_follow_the_schemas(tiny_dataset):
    schemas.validate(first_record(tiny_dataset), "frame")
    schemas.validate(json.loads((tiny_dataset / "manifest.json").read_text()), "manifest")
    schemas.check_index_schema(pq.read_schema(tiny_dataset / "frames.parquet"), "frames", "frames.parquet")


@pytest.mark.parametrize("mutate,where", [
    (lambda r: r.pop("cam2world"), "cam2world"),
    (lambda r: r.__setitem__("K", [[1, 0, 0], [0, 1, 0]]), "K"),
    (lambda r: r.__setitem__("video", 100), "video"),
    (lambda r: r["instances"].__setitem__("0", {"class_id": 1, "class_name": "Wall"}), "instances"),
    (lambda r: r.__setitem__("extra", 1), "extra"),
])
def test_a_bad_frame_record_is_refused_with_where_and_what(tiny_dataset, mutate, where):
    record = copy.deepcopy(first_record(tiny_dataset))
    mutate(record)
    with pytest.raises(schemas.SchemaError, match=r"shard\.tar: not a valid frame record") as e:
        schemas.validate(record, "frame", where="shard.tar")
    assert where in str(e.value) and "\n" not in str(e.value)


def test_a_valid_pair_record_passes_and_a_dotted_key_does_not():
    eye3 = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]
    eye4 = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    pair = {"schema_version": 1, "pair_id": 3, "scene": 0, "video": 1, "src_t": 4, "tgt_t": 6,
            "src_key": "s000000_v01_t0004", "tgt_key": "s000000_v01_t0006", "K_src": eye3, "K_tgt": eye3,
            "src_cam2world": eye4, "tgt_cam2world": eye4, "angle_deg": 30.0, "baseline_m": 0.25,
            "covisibility": 0.8, "split": "train"}
    schemas.validate(pair, "pair")
    with pytest.raises(schemas.SchemaError, match="src_key"):
        schemas.validate({**pair, "src_key": "a.b"}, "pair")


def test_index_schema_mismatch_is_named():
    table = pa.table({"key": ["x"], "scene": pa.array([1], pa.int64())})
    with pytest.raises(schemas.SchemaError, match="'scene' is int64"):
        schemas.check_index_schema(table.schema, "frames", "frames.parquet")


@pytest.mark.parametrize("mutate,where,reason", [
    (lambda m: m.__setitem__("kind", "framez"), "kind", "'frames' or 'pairs'"),
    (lambda m: m["counts"].__setitem__("scenes", "x" * 500), "counts/scenes", "not of type 'integer'"),
    (lambda m: m.__setitem__("shards", ["x" * 5000]), "shards/0", "not of type 'object'"),
    (lambda m: m["shards"][1].__setitem__("sha256", "y" * 300), "shards/1/sha256", "does not match"),
    (lambda m: m.__setitem__("index", {"a": list(range(500))}), "index", "required property"),
    (lambda m: m.__setitem__("zzz", 1), "(top level)", "'zzz' was unexpected"),
    (lambda m: m["generator"].pop("seed"), "generator", "'seed' is a required property"),
])
def test_a_bad_manifest_is_refused_in_a_short_line_with_where_and_what(tiny_dataset, mutate, where, reason):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    mutate(manifest)
    with pytest.raises(schemas.SchemaError) as e:
        schemas.validate(manifest, "manifest", where="DATA/manifest.json")
    message = str(e.value)
    assert message.startswith(f"DATA/manifest.json: not a valid manifest record: at {where}: "), message
    assert reason in message and "\n" not in message and len(message) < 200, message


def test_version_2_records_take_keys_past_9999_and_a_source_version_1_records_do_not(tiny_dataset):
    v2 = {**first_record(tiny_dataset), "t": 12345, "source": "seq-01/frame-012345.color.png", "near_far": [0.5, 4.0]}
    assert v2["schema_version"] == 2
    schemas.validate(v2, "frame")
    v1 = {**first_record(tiny_dataset), "schema_version": 1, "t": 9999}
    schemas.validate(v1, "frame")
    for bad, where in (({"t": 10000}, "t"), ({"source": "a.png"}, "schema_version"), ({"near_far": [1.0, 2.0]}, "schema_version")):
        with pytest.raises(schemas.SchemaError, match=f"at {where}: "):
            schemas.validate({**v1, **bad}, "frame")
    with pytest.raises(schemas.SchemaError, match="schema_version"):
        schemas.validate({**v1, "schema_version": 4}, "frame")
    with pytest.raises(schemas.SchemaError, match="near_far"):
        schemas.validate({**v2, "near_far": [0.0, 1.0]}, "frame")


def test_a_frame_manifest_lists_sources_from_version_2_only(tiny_dataset):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    sources = {"0": {"name": "chess", "videos": ["chess/seq-01", "chess/seq-02"], "dropped": {"depth_invalid": 7}}}
    schemas.validate({**manifest, "sources": sources}, "manifest")
    schemas.validate({**manifest, "schema_version": 1}, "manifest")
    with pytest.raises(schemas.SchemaError, match="at schema_version: 1 is less than the minimum of 2"):
        schemas.validate({**manifest, "schema_version": 1, "sources": sources}, "manifest")
    for bad in ({"00": sources["0"]}, {"0": {"name": "", "videos": ["a"]}}, {"0": {"name": "a", "videos": []}},
                {"0": {**sources["0"], "dropped": {"frames": -1}}}):
        with pytest.raises(schemas.SchemaError, match="sources"):
            schemas.validate({**manifest, "sources": bad}, "manifest")


@pytest.mark.parametrize("edit,valid", [
    ({}, True),  # today's window pairing: no pairing recorded
    ({"pairing": "window"}, True),
    ({"frame_step": 3, "min_baseline": 0.2}, True),
    ({"pairing": "nearest", "pairs_per_frame": 2}, True),  # a nearest pairing records no window
    ({"pairing": "nearest"}, False),  # but its pairs per frame
    ({"pairing": "random"}, False),
    ({"frame_step": 0}, False),
    ({"min_baseline": -1}, False),
], ids=lambda x: x if isinstance(x, bool) else ",".join(f"{k}={v}" for k, v in x.items()) or "window")
def test_a_pair_manifests_config_records_its_pairing(tiny_pairs, edit, valid):
    manifest = json.loads((tiny_pairs / "manifest.json").read_text())
    if edit.get("pairing") == "nearest":
        for name in ("window", "stride", "pairs_per_window"):
            del manifest["config"][name]
    manifest["config"].update(edit)
    if not valid:
        with pytest.raises(schemas.SchemaError, match="not a valid manifest"):
            schemas.validate(manifest, "manifest")
        return
    schemas.validate(manifest, "manifest")
    del manifest["config"]["pairs_per_window" if "window" in manifest["config"] else "pairs_per_frame"]
    with pytest.raises(schemas.SchemaError):  # either pairing's own settings are required
        schemas.validate(manifest, "manifest")


@pytest.mark.parametrize("text,reason", [
    ("[" * 200000 + "]" * 200000, "nested too deeply"),  # a RecursionError traceback before
    ('{"kind": ' + "1" * 5000 + "}", "Exceeds the limit"),  # Python's int digits limit, named no file before
    ('{"kind": "frames"', "Expecting"),
])
def test_a_manifest_that_does_not_parse_is_one_line_naming_it(tmp_path, text, reason):
    from nrc_data.contract.manifest import load_manifest
    from nrc_data.run.errors import DatasetError

    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(DatasetError) as e:
        load_manifest(tmp_path)
    message = str(e.value)
    assert message.startswith(f"{tmp_path / 'manifest.json'}: not valid JSON (") and reason in message
    assert "\n" not in message


def _schema_version_enums(node, where=""):
    """(JSON path, enum) of every ``schema_version`` a schema document enumerates (not the
    conditions on it: ``{"minimum": 2}`` where a property came with version 2)."""
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "properties" and "enum" in value.get("schema_version", {}):
                yield f"{where}/properties/schema_version", value["schema_version"]["enum"]
            yield from _schema_version_enums(value, f"{where}/{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _schema_version_enums(value, f"{where}/{i}")


def test_every_schemas_readable_versions_are_the_contracts_read_versions():
    from nrc_data.contract.fields import READ_VERSIONS, SCHEMA_VERSION, UNPOSED_VERSION

    found = {name: list(_schema_version_enums(schemas._read(name))) for name in schemas.SCHEMA_FILES}
    assert {name: len(enums) for name, enums in found.items()} == {"frame.schema.json": 1, "pair.schema.json": 1,
                                                                   "manifest.schema.json": 2}
    for name, enums in found.items():
        for where, enum in enums:
            assert enum == list(READ_VERSIONS), f"{name}#{where}"
    assert SCHEMA_VERSION == 2 and max(READ_VERSIONS) == UNPOSED_VERSION == 3  # posed data keeps version 2's bytes


def test_the_pair_manifest_schemas_defaults_are_the_contracts():
    from nrc_data.contract.manifest import PAIR_CONFIG_DEFAULTS
    from nrc_data.datasets.shard import ShardConfig

    config = schemas._read("manifest.schema.json")["$defs"]["pairs"]["properties"]["config"]["properties"]
    for name, default in PAIR_CONFIG_DEFAULTS.items():
        assert config[name].get("default") == default, name  # None: stated by no "default"
        assert getattr(ShardConfig(), name) == default


def test_the_index_schemas_field_columns_are_the_field_tables():
    """index.arrow.json lists each field's offset and size columns, in the table's order, before
    the record's: nullable for a map (a frame may lack it), optional for an opt-in field (an index
    holds them only where its frames have the field)."""
    from nrc_data.contract.fields import FIELDS, PAIR_FIELDS, POSED, RECORD

    for kind, fields in (("frames", FIELDS), ("pairs", PAIR_FIELDS)):
        columns = schemas._read("index.arrow.json")[kind]
        first = next(i for i, c in enumerate(columns) if c["name"].endswith(("_offset", "_size")))
        expected = [{"name": f"{name}_{part}", "type": "int64", **({"nullable": True} if f.is_map else {}),
                     **({"optional": True} if f.opt_in else {})} for name, f in fields.items() for part in ("offset", "size")]
        expected += [{"name": f"{RECORD}_{part}", "type": "int64"} for part in ("offset", "size")]
        assert columns[first:] == expected, kind
        held_all = [name for name, f in FIELDS.items() if f.opt_in] + [POSED]
        assert [c["name"] for c in columns] == schemas.index_schema(kind, held_all).names


def test_an_index_is_checked_for_the_opt_in_fields_it_holds_and_accepted_without_them(tiny_dataset, normal_dataset):
    plain, with_normals = (pq.read_schema(root / "frames.parquet") for root in (tiny_dataset, normal_dataset))
    assert "normal_offset" not in plain.names and {"normal_offset", "normal_size"} <= set(with_normals.names)
    for schema in (plain, with_normals):
        schemas.check_index_schema(schema, "frames", "frames.parquet")
    assert schemas.held_fields(plain) == () and schemas.held_fields(with_normals) == ("normal",)
    half = with_normals.remove(with_normals.get_field_index("normal_size"))
    with pytest.raises(schemas.SchemaError, match="frames.parquet: index lacks column 'normal_size'"):
        schemas.check_index_schema(half, "frames", "frames.parquet")
    wrong = with_normals.set(with_normals.get_field_index("normal_offset"), pa.field("normal_offset", pa.string()))
    with pytest.raises(schemas.SchemaError, match="'normal_offset' is string, expected int64"):
        schemas.check_index_schema(wrong, "frames", "frames.parquet")


def test_the_frame_schema_requires_the_record_keys_that_say_a_fields_scale():
    from nrc_data.contract.fields import FIELDS

    frame = schemas._read("frame.schema.json")
    for key in {f.record_scale for f in FIELDS.values() if f.record_scale}:
        assert key in frame["required"] and frame["properties"][key] == {"type": "number", "exclusiveMinimum": 0}

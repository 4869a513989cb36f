"""Frame records (contract/records.py): the cameras cut out of a record's JSON as a parser reads them."""

import json

import pyarrow.parquet as pq
import pytest
from conftest import read_field

from nrc_data.contract.records import camera_json


def test_camera_json_cuts_out_exactly_what_a_json_parser_reads(tiny_dataset):
    rows = pq.read_table(tiny_dataset / "frames.parquet").slice(0, 5).to_pylist()
    for row in rows:
        raw = read_field(tiny_dataset, row, "json")
        record = json.loads(raw)
        k, pose = camera_json(raw)
        assert json.loads(k) == record["K"] and json.loads(pose) == record["cam2world"]
        # Laid out by another writer (spaces, other key order) or with a second "K": parsed.
        for other in (json.dumps(record, indent=2).encode(),
                      json.dumps({"extra": {"K": [[0]]}, **record}, separators=(",", ":")).encode()):
            k, pose = camera_json(other)
            assert json.loads(k) == record["K"] and json.loads(pose) == record["cam2world"]
        for bad in (float("nan"), float("inf")):  # strict JSON readers (the loader's) refuse these
            record["K"][0][0] = bad
            for layout in ({"separators": (",", ":")}, {"indent": 1}):
                with pytest.raises(ValueError, match="non-finite"):
                    camera_json(json.dumps(record, **layout).encode())


def test_a_pair_record_holds_its_frames_camera_text_as_it_is_and_follows_the_pair_schema(tiny_dataset):
    from nrc_data.contract import schemas
    from nrc_data.contract.records import pair_record

    rows = pq.read_table(tiny_dataset / "frames.parquet").slice(0, 2).to_pylist()
    (k_src, pose_src), (k_tgt, pose_tgt) = (camera_json(read_field(tiny_dataset, row, "json")) for row in rows)
    raw = pair_record(7, 0, 0, 0, 1, rows[0]["key"], rows[1]["key"], 12.5, 0.25, None, "train",
                      (k_src, k_tgt, pose_src, pose_tgt))
    record = json.loads(raw)
    schemas.validate(record, "pair")
    assert list(record) == ["schema_version", "pair_id", "scene", "video", "src_t", "tgt_t", "src_key", "tgt_key",
                            "angle_deg", "baseline_m", "covisibility", "split", "K_src", "K_tgt", "src_cam2world",
                            "tgt_cam2world"]
    assert (record["pair_id"], record["covisibility"], record["split"]) == (7, None, "train")
    for name, text in (("K_src", k_src), ("K_tgt", k_tgt), ("src_cam2world", pose_src), ("tgt_cam2world", pose_tgt)):
        assert f'"{name}":'.encode() + text in raw  # the frames' own text, byte for byte


def test_a_frames_fields_are_its_attributes_and_only_the_tables_fields_are_taken():
    import numpy as np

    from nrc_data.contract.records import Frame

    frame = Frame({"scene": 1, "video": 2, "t": 3}, {"rgb": np.zeros((2, 3, 3), np.uint8), "depth": None})
    assert frame.key == "s000001_v02_t0003" and set(frame.fields) == {"rgb"}
    assert frame.rgb.shape == (2, 3, 3) and frame.depth is None and frame.inst is None
    frame.inst = np.ones((2, 3), np.uint16)  # an attribute set is the field set
    assert frame.fields["inst"] is frame.inst
    frame.inst = None
    assert "inst" not in frame.fields
    with pytest.raises(AttributeError):
        frame.colour
    with pytest.raises(ValueError, match="unknown frame fields \\['colour'\\]"):
        Frame({}, {"colour": np.zeros((2, 3, 3), np.uint8)}, "k")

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

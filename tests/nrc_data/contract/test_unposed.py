"""Frames without a pose (schema 3): their record, index rows and manifest, read back; posed data
keeps version 2; a version this nrc does not read is refused in one line."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from nrc_data.contract import schemas
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame, frame_record, is_posed, own_view_pose
from nrc_data.contract.writer import FrameStore
from nrc_data.datasets.shard import ShardConfig, shard
from nrc_data.datasets.shard.index import FrameIndex
from nrc_data.run.errors import DatasetError
from tests.conftest import write_frames

K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
MOVED = np.array([[1.0, 0, 0, 0.5], [0, 1, 0, 1.5], [0, 0, 1, -2.0], [0, 0, 0, 1]])


def test_an_unposed_frames_record_is_version_3_with_posed_false_over_the_identity_and_a_posed_ones_version_2():
    unposed = frame_record(0, 0, 0, "Imported", K, None, 16, 12)
    assert unposed["schema_version"] == 3 and unposed["posed"] is False
    assert unposed["cam2world"] == np.eye(4).tolist() and not is_posed(unposed)
    schemas.validate(unposed, "frame")
    posed = frame_record(0, 0, 0, "Imported", K, MOVED, 16, 12)
    assert posed["schema_version"] == 2 and "posed" not in posed and is_posed(posed)
    np.testing.assert_array_equal(own_view_pose(posed), MOVED)
    np.testing.assert_array_equal(own_view_pose({**unposed, "cam2world": MOVED.tolist()}), np.eye(4))
    for bad, where in (({"cam2world": MOVED.tolist()}, "cam2world"), ({"schema_version": 2}, "schema_version"),
                       ({"posed": True}, "posed")):
        with pytest.raises(schemas.SchemaError, match=f"at {where}"):
            schemas.validate({**unposed, **bad}, "frame")


def _two_scenes(root, posed_scene: bool = True):
    """Scene 0 posed (if ``posed_scene``: else unposed too), scene 1 unposed, two frames each."""
    store = FrameStore(root)
    store.claim({"backend": "test", "seed": 0})
    for scene, pose in ((0, MOVED if posed_scene else None), (1, None)):
        store.write_shard(scene, [Frame(frame_record(scene, 0, t, "Imported", K, pose, 16, 12),
                                        {"rgb": np.full((12, 16, 3), 9 * t, np.uint8)}) for t in range(2)], 95)
    return store.finalize({})


def test_a_dataset_holding_unposed_frames_is_version_3_its_index_saying_which_frames_have_no_pose(tmp_path):
    manifest = _two_scenes(tmp_path / "d")
    assert manifest["schema_version"] == 3 and manifest["counts"]["unposed"] == 2
    assert load_manifest(tmp_path / "d") == manifest
    table = load_index(tmp_path / "d", manifest)
    assert table.column("posed").to_pylist() == [None, None, False, False]  # the posed scene's part has none
    assert len(FrameIndex.load(tmp_path / "d", manifest).scene) == 4  # the sharder's index takes them
    with FrameReader(tmp_path / "d") as reader:
        frame = reader.frame(table.to_pylist()[2])
    assert frame.record["posed"] is False and frame.rgb.shape == (12, 16, 3)


def test_a_posed_dataset_is_version_2_without_a_posed_column_or_count(tmp_path):
    manifest = load_manifest(write_frames(tmp_path / "d", [MOVED, MOVED]))
    assert manifest["schema_version"] == 2 and "unposed" not in manifest["counts"]
    assert "posed" not in pq.read_schema(tmp_path / "d" / "frames.parquet").names


def test_commands_that_need_poses_refuse_unposed_frames_in_one_line_naming_the_dataset(tmp_path):
    from nrc_data.datasets.cameras import scene_cameras
    from nrc_data.datasets.poses import check_poses
    from nrc_data.sources.export import export_as

    data = write_frames(tmp_path / "d", [None, None, None])
    needs = [(lambda: shard(data, tmp_path / "p", ShardConfig(window=2, max_angle=None)), "pairs need posed frames"),
             (lambda: check_poses(data), "--poses checks poses"), (lambda: scene_cameras(data, None), "--cameras draws"),
             (lambda: export_as("transforms-json", data, tmp_path / "e"), "an export writes each frame's camera pose"),
             (lambda: export_as("colmap", data, tmp_path / "c"), "an export writes each frame's camera pose")]
    for command, why in needs:
        with pytest.raises(DatasetError) as e:
            command()
        message = str(e.value)
        assert message.startswith(f"{data}: 3 of its 3 frames have no pose (an import of single images") and why in message
        assert "\n" not in message
    assert not any((tmp_path / name).exists() for name in "pec")


def test_a_record_or_manifest_of_a_version_this_nrc_does_not_read_is_refused_in_one_line(tmp_path):
    data = write_frames(tmp_path / "d", [MOVED])
    manifest = load_manifest(data)
    (data / "manifest.json").write_text(json.dumps({**manifest, "schema_version": 4}))
    with pytest.raises(DatasetError, match=r"manifest.json: schema_version 4, this nrc reads 1, 2, 3 "):
        load_manifest(data)
    row = load_index(data, manifest).to_pylist()[0]
    with FrameReader(data) as reader:
        record = reader.record(row)
        reader.read = lambda row, field: json.dumps({**record, "schema_version": 4}).encode()
        with pytest.raises(DatasetError, match=r"frame s000000_v00_t0000: schema_version 4, this nrc reads 1, 2, 3"):
            reader.record(row)

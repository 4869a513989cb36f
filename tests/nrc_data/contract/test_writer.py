"""The frame store (contract/writer.py): an imported scene's source kept in its part, listed in
the manifest's sources; a collected scene's part and manifest without one."""

import json

import numpy as np
import pyarrow.parquet as pq

from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore


def frames(scene: int, videos: int = 2):
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    for video in range(videos):
        for t in range(2):
            yield Frame(np.full((12, 16, 3), 10 * t, np.uint8), None, None,
                        frame_record(scene, video, t, "Imported", K, np.eye(4), 16, 12, source=f"{t}.png"))


def test_an_imported_scenes_source_is_kept_in_its_part_and_listed_by_the_manifest(tmp_path):
    store = FrameStore(tmp_path / "d")
    store.claim({"backend": "test", "seed": 0})
    for scene, name in ((0, "chess"), (1, "fire")):
        seen = []

        def counted():  # the report grows as the frames are written
            for frame in frames(scene):
                seen.append(frame.key)
                yield frame

        def source(name=name):  # called once the frames are written: the report is complete
            return {"name": name, "videos": [f"{name}/seq-01", f"{name}/seq-02"], "dropped": {"skipped": len(seen)},
                    "report": {"first_skipped": ["x"]}}

        store.write_shard(scene, counted(), 90, source)
    manifest = store.finalize({})
    assert manifest["sources"] == {"0": {"name": "chess", "videos": ["chess/seq-01", "chess/seq-02"],
                                         "dropped": {"skipped": 4}},
                                   "1": {"name": "fire", "videos": ["fire/seq-01", "fire/seq-02"],
                                         "dropped": {"skipped": 4}}}
    assert store.read_source(1)["report"] == {"first_skipped": ["x"]}  # the part alone keeps the rest


def test_a_collected_scene_has_no_source(tiny_dataset):
    store = FrameStore(tiny_dataset)
    assert store.read_source(0) is None
    assert set(pq.read_schema(store.part_path(0)).metadata) == {b"nrc_shard"}
    assert "sources" not in json.loads((tiny_dataset / "manifest.json").read_text())

"""Verifying a dataset (datasets/verify.py) through its index."""

import json
import shutil


def test_verify_reads_an_index_whose_row_groups_cut_across_shards(tiny_dataset, tmp_path):
    import pyarrow.parquet as pq

    from nrc_data.datasets.verify import verify
    from nrc_data.run.fileio import sha256_file, write_json_atomic

    def rewrite(root, table, **options):
        pq.write_table(table, root / "frames.parquet", **options)
        manifest = json.loads((root / "manifest.json").read_text())
        manifest["index"]["sha256"] = sha256_file(root / "frames.parquet")
        write_json_atomic(root / "manifest.json", manifest)

    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    table = pq.read_table(root / "frames.parquet")
    rewrite(root, table, row_group_size=5)  # 24 rows a shard: groups straddle shards
    report = verify(root, workers=2)
    assert report.ok and report.samples == 72
    rewrite(root, table.take(list(range(0, 72, 2)) + list(range(1, 72, 2))))
    assert "frames.parquet: the rows of frames/frames-000000.tar are not together" in "\n".join(verify(root).problems)


def test_verify_refuses_a_near_bound_beyond_the_far_one(tmp_path):
    import numpy as np

    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.contract.writer import FrameStore
    from nrc_data.datasets.verify import verify

    store = FrameStore(tmp_path / "d")
    store.claim({"backend": "test", "seed": 0})
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    store.write_shard(0, [Frame(np.zeros((12, 16, 3), np.uint8), None, None,
                                frame_record(0, 0, t, "Imported", K, np.eye(4), 16, 12, near_far=near_far))
                          for t, near_far in enumerate([(0.5, 4.0), (4.0, 0.5)])], 90)
    store.finalize({})
    assert verify(tmp_path / "d").problems == [
        f"{tmp_path / 'd/frames/frames-000000.tar'}: sample s000000_v00_t0001: record's near_far [4.0, 0.5] has near "
        "beyond far"]

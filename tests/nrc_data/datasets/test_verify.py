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

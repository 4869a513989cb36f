"""Verifying a dataset (datasets/verify.py) through its index, without it, and against the
manifest's class table."""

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
    store.write_shard(0, [Frame(frame_record(0, 0, t, "Imported", K, np.eye(4), 16, 12, near_far=near_far),
                                {"rgb": np.zeros((12, 16, 3), np.uint8)})
                          for t, near_far in enumerate([(0.5, 4.0), (4.0, 0.5)])], 90)
    store.finalize({})
    assert verify(tmp_path / "d").problems == [
        f"{tmp_path / 'd/frames/frames-000000.tar'}: sample s000000_v00_t0001: record's near_far [4.0, 0.5] has near "
        "beyond far"]


def test_without_its_index_verify_says_so_in_one_line_and_checks_the_shards_alone(tiny_dataset, tiny_pairs, tmp_path):
    from nrc_data.datasets.verify import verify

    for source, index in ((tiny_dataset, "frames.parquet"), (tiny_pairs, "pairs.parquet")):
        root = shutil.copytree(source, tmp_path / index)
        (root / index).unlink()
        report = verify(root)  # was: 67 problems, 20 "no row in the index" a shard
        assert report.problems == [f"{root / index}: missing (listed in the manifest)"]
        assert report.samples == json.loads((root / "manifest.json").read_text())["counts"][root.name.split(".")[0]]
        (root / index).write_bytes(b"not parquet")  # unreadable: one line too
        problems = verify(root).problems
        assert len(problems) == 2 and problems[0].endswith("sha256 differs from the manifest's (file changed or corrupt)")
        assert problems[1].startswith(f"{root / index}: unreadable index")
    damaged = shutil.copytree(tiny_dataset, tmp_path / "damaged")
    (damaged / "frames.parquet").unlink()
    tar = damaged / "frames/frames-000001.tar"
    tar.write_bytes(tar.read_bytes()[:-2048])  # the shards are still checked without the index
    assert any(str(tar) in p and "sha256" in p for p in verify(damaged).problems)


def test_the_frame_records_class_names_are_checked_against_the_manifests_class_table(tiny_dataset, tmp_path):
    import webdataset as wds

    from nrc_data.datasets.verify import verify

    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    manifest = json.loads((root / "manifest.json").read_text())
    record = json.loads(next(iter(wds.WebDataset(str(root / "frames/frames-000000.tar"), shardshuffle=False)))["json"])
    inst, v = sorted(record["instances"].items(), key=lambda kv: int(kv[0]))[0]
    cid, name = str(v["class_id"]), v["class_name"]
    renamed = {**manifest, "classes": {**manifest["classes"], cid: name + "X"}}
    (root / "manifest.json").write_text(json.dumps(renamed))
    problems = verify(root).problems
    first = f"{root / 'frames/frames-000000.tar'}: sample {record_key(record)}: instance {inst}'s class {cid} is " \
            f"{name!r}, the manifest's classes call {cid} {name + 'X'!r}"
    assert first in problems, problems[:3]  # was: ok
    dropped = {**manifest, "classes": {k: n for k, n in manifest["classes"].items() if k != cid}}
    (root / "manifest.json").write_text(json.dumps(dropped))
    assert any(f"class {cid} ({name!r}) is not in the manifest's classes" in p for p in verify(root).problems)


def record_key(record):
    from nrc_data.contract.fields import frame_key

    return frame_key(record["scene"], record["video"], record["t"])


def test_decoding_verify_checks_that_normals_are_unit_where_a_surface_is_and_names_the_frame(tmp_path):
    import numpy as np

    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.contract.writer import FrameStore
    from nrc_data.datasets.verify import verify

    unit = np.zeros((12, 16, 3))
    unit[:, :8] = (0.6, 0, -0.8)  # the right half: no surface (0)
    short = unit.copy()
    short[3, 2] = (0.3, 0, -0.4)  # one vector half as long
    store = FrameStore(tmp_path / "d")
    store.claim({"backend": "test", "seed": 0})
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    store.write_shard(0, [Frame(frame_record(0, 0, t, "Imported", K, np.eye(4), 16, 12),
                                {"rgb": np.zeros((12, 16, 3), np.uint8), "normal": normal})
                          for t, normal in enumerate([unit, short])], 90)
    store.finalize({})
    assert verify(tmp_path / "d").ok  # without decoding, the images are not looked at
    assert verify(tmp_path / "d", decode=True).problems == [
        f"{tmp_path / 'd/frames/frames-000000.tar'}: sample s000000_v00_t0001: normal.png: 1 of its 96 vectors are "
        "not of unit length (one is 0.5 long)"]

"""Decoding pairs into batches (loading/decode.py): values as the records and images hold them,
rays that agree with the target camera, corrupt samples (undecodable, lacking a field, cameras
the contract cannot mean) skipped, counted and named, a pair of another size a clear error."""

import json
import re
import warnings
import zlib

import cv2
import numpy as np
import pytest
from conftest import all_records, first_shard_samples, write_pair_shard, zero_tail

from nrc_data.loading import make_loader
from nrc_data.loading.decode import CorruptSample, MixedSizes, add_rays, decode_pair
from nrc_data.run.errors import DatasetError


def test_poses_depth_and_rays_equal_the_pair_records(tiny_pairs):
    records = all_records(tiny_pairs)
    batch = next(iter(make_loader(tiny_pairs, batch_size=4, num_workers=0, rays=32)))
    for i, key in enumerate(batch["__key__"]):
        sample = records[key]
        record = json.loads(sample["json"])
        np.testing.assert_allclose(batch["src_cam2world"][i].numpy(), record["src_cam2world"], atol=1e-6)
        np.testing.assert_allclose(batch["K_tgt"][i].numpy(), record["K_tgt"], atol=1e-5)
        depth_mm = cv2.imdecode(np.frombuffer(sample["tgt_depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert depth_mm.max() > 255  # 16-bit values, which an 8-bit decoder would have lost
        np.testing.assert_allclose(batch["tgt_depth"][i].numpy(), depth_mm * 0.001, atol=1e-6)
        # Images and ids too, in every row (all but a batch's first are decoded in place).
        ids = cv2.imdecode(np.frombuffer(sample["src_inst.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(batch["src_inst"][i].numpy(), ids)
        rgb = cv2.imdecode(np.frombuffer(sample["tgt.jpg"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.abs(batch["tgt"][i].permute(1, 2, 0).numpy() * 255 - rgb).max() < 2.01
        # Each ray starts at the target camera, its colour is the target pixel, and its
        # point at the pixel's depth projects back onto that pixel.
        u, v = batch["rays_uv"][i, :, 0], batch["rays_uv"][i, :, 1]
        np.testing.assert_allclose(batch["rays_rgb"][i].numpy(), batch["tgt"][i][:, v, u].T.numpy())
        np.testing.assert_allclose(batch["rays_o"][i].numpy(), np.tile(np.array(record["tgt_cam2world"])[:3, 3], (32, 1)), atol=1e-5)
        T = np.array(record["tgt_cam2world"])
        z = batch["rays_depth"][i].numpy()
        d = batch["rays_d"][i].numpy()
        cam_z = d @ T[:3, 2]  # cosine to the optical axis
        points = batch["rays_o"][i].numpy() + d * (z / cam_z)[:, None]
        pc = (points - T[:3, 3]) @ T[:3, :3]
        K = np.array(record["K_tgt"])
        np.testing.assert_allclose(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], u.numpy() + 0.5, atol=1e-3)
        np.testing.assert_allclose(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2], v.numpy() + 0.5, atol=1e-3)


def taller_in_header(data):  # one flipped bit of the JPEG frame header: 48 rows read as 8240
    d = bytearray(data)
    d[d.index(b"\xff\xc0") + 5] ^= 0x20
    return bytes(d)


def png_claiming(width, height):
    """A 16-bit grey PNG, CRCs valid, whose header claims ``width`` x ``height`` for 4 pixels."""
    def chunk(kind, body):
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([16, 0, 0, 0, 0])
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(bytes(10)))
            + chunk(b"IEND", b""))


def with_record(data, edit):
    """A pair's json member with its record changed by ``edit`` (in place)."""
    record = json.loads(data)
    edit(record)
    return json.dumps(record).encode()


@pytest.mark.parametrize("workers, batch_size", [(0, 1), (0, 3), (1, 3)])
@pytest.mark.parametrize("member, spoil", [("tgt.jpg", zero_tail), ("tgt.jpg", taller_in_header),
                                           ("src_depth.png", lambda data: png_claiming(2**31 - 1, 2**31 - 1)),
                                           ("src_depth.png", lambda data: png_claiming(0, 5)),
                                           ("tgt_inst.png", lambda data: b""),
                                           ("json", lambda data: None), ("tgt.jpg", lambda data: None),  # left out
                                           ("json", lambda data: json.dumps({**json.loads(data), "K_tgt": [[1, 2, 3]]}).encode()),
                                           ("json", lambda data: json.dumps({**json.loads(data), "src_cam2world": 5}).encode()),
                                           ("json", lambda data: with_record(data, lambda r: r["tgt_cam2world"][0].__setitem__(3, 1e300)))])
def test_a_corrupt_image_is_skipped_counted_and_named(tiny_pairs, tmp_path, workers, batch_size, member, spoil):
    # batch_size 3 puts the corrupt sample in a batch's third row, decoded in place: the next
    # sample must take the row whole, and damage must not pass for another image size.
    samples = first_shard_samples(tiny_pairs)
    bad = samples[2]["__key__"]
    path = write_pair_shard(tmp_path / "bad.tar", samples, lambda key, name, data: spoil(data) if key == bad and name == member else data)
    loader = make_loader(path, batch_size=batch_size, num_workers=workers, shuffle=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batches = list(loader)
    good = [s for s in samples if s["__key__"] != bad]
    assert [k for b in batches for k in b["__key__"]] == [s["__key__"] for s in good]
    assert len(batches) == -(-len(good) // batch_size)  # batches filled past the corrupt sample
    assert loader.skipped == 1
    if workers == 0:  # a worker's warning goes to its own stderr
        assert any(bad in str(w.message) and "bad.tar" in str(w.message) for w in caught)
    rows = [(b, i) for b in batches for i in range(len(b["__key__"]))]
    for (batch, i), sample in zip(rows, good):  # every row its own sample's, none stale
        depth = cv2.imdecode(np.frombuffer(sample["src_depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(batch["src_depth"][i].numpy(), depth * 0.001, atol=1e-6)
        np.testing.assert_allclose(batch["K_src"][i].numpy(), json.loads(sample["json"])["K_src"], atol=1e-5)


@pytest.mark.filterwarnings("ignore:skipping corrupt sample")
def test_in_order_samples_none_of_which_decodes_end_in_a_clear_error_with_workers_or_without(tiny_pairs, tmp_path):
    # Not an epoch of no batches without a word (and loader.skipped 0).
    shard = write_pair_shard(tmp_path / "corrupt.tar", first_shard_samples(tiny_pairs),
                             lambda key, name, data: zero_tail(data) if name == "tgt.jpg" else data)
    messages = []
    for workers in (0, 2):
        loader = make_loader(shard, batch_size=3, num_workers=workers, shuffle=False)
        with pytest.raises(DatasetError, match="corrupt.tar: none of the 10 samples this epoch read decodes") as e:
            list(loader)
        assert loader.skipped == 10
        messages.append(str(e.value))
    assert messages[0] == messages[1] and "\n" not in messages[1]  # not torch's traceback of the worker


@pytest.mark.filterwarnings("ignore:skipping corrupt sample")
@pytest.mark.parametrize("workers", [0, 2])
def test_in_order_corrupt_samples_after_a_reader_s_last_batch_are_counted(tiny_pairs, tmp_path, workers):
    samples = first_shard_samples(tiny_pairs)
    # Each after a full batch at the end of a block (one reader: 0..9; two, batch 3: 0..5, 6..9).
    bad = {samples[i]["__key__"] for i in (3, 4, 5, 9)}
    shard = write_pair_shard(tmp_path / "tail.tar", samples, lambda key, name, data: zero_tail(data)
                             if key in bad and name == "tgt.jpg" else data)
    loader = make_loader(shard, batch_size=3, num_workers=workers, shuffle=False)
    keys = [k for b in loader for k in b["__key__"]]
    assert sorted(keys) == sorted(s["__key__"] for s in samples if s["__key__"] not in bad)
    assert loader.skipped == 4


def test_a_batch_of_mixed_sizes_is_a_clear_error(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    first, odd = samples[0]["__key__"], samples[1]["__key__"]

    def shrink(key, name, data):  # the second sample's source image at half size
        if key != odd or name != "src.jpg":
            return data
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return cv2.imencode(".jpg", cv2.resize(image, (24, 24)))[1].tobytes()

    loader = make_loader(write_pair_shard(tmp_path / "mixed.tar", samples, shrink), batch_size=2, num_workers=0,
                         shuffle=False, epoch_pairs=4)
    with pytest.raises(DatasetError, match=f"mixed.tar: sample {odd}: src is \\(24, 24, 3\\) uint8, in the batch's first sample {first} \\(48, 48, 3\\)"):
        next(iter(loader))
    # Larger, a depth map larger, and a depth map missing: each named, none a stale row.
    for edit, member, says in [(lambda data: cv2.imencode(".jpg", np.zeros((64, 64, 3), np.uint8))[1].tobytes(), "src.jpg", "src is \\(64, 64, 3\\) uint8"),
                       (lambda data: cv2.imencode(".png", np.ones((64, 64), np.uint16))[1].tobytes(), "tgt_depth.png", "tgt_depth is \\(64, 64\\) uint16"),
                       (lambda data: None, "tgt_depth.png", "tgt_depth is missing")]:
        def change(key, name, data, edit=edit, member=member):
            return edit(data) if key == odd and name == member else data
        path = write_pair_shard(tmp_path / "mixed.tar", samples, change)
        with pytest.raises(DatasetError, match=f"sample {odd}: {says}, in the batch's first sample {first}"):
            next(iter(make_loader(path, batch_size=2, num_workers=0, shuffle=False, epoch_pairs=4)))


def opencv(data):
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def test_decode_pair_gives_the_stored_images_maps_and_cameras_into_a_row_or_not(tiny_pairs):
    sample = first_shard_samples(tiny_pairs)[1]
    record = json.loads(sample["json"])
    pair = decode_pair(sample)
    assert set(pair) == {"__key__", "__url__", "src", "tgt", "src_depth", "tgt_depth", "src_inst", "tgt_inst",
                         "K_src", "K_tgt", "src_cam2world", "tgt_cam2world"}
    assert (pair["__key__"], pair["__url__"]) == (sample["__key__"], sample["__url__"])
    for side in ("src", "tgt"):
        reference = opencv(sample[f"{side}.jpg"])[..., ::-1].astype(int)  # OpenCV decodes to BGR
        assert pair[side].dtype == np.uint8 and pair[side].shape == (48, 48, 3)
        assert np.abs(pair[side].astype(int) - reference).max() <= 2  # simplejpeg and OpenCV's libjpeg may round apart
        for name in (f"{side}_depth", f"{side}_inst"):
            assert pair[name].dtype == np.uint16
            np.testing.assert_array_equal(pair[name], opencv(sample[f"{name}.png"]))
        for name in (f"K_{side}", f"{side}_cam2world"):
            assert pair[name].dtype == np.float32
            np.testing.assert_array_equal(pair[name], np.array(record[name], np.float32))
    row = {name: np.full_like(pair[name], 7) for name in ("src", "tgt", "src_depth", "tgt_depth", "K_src")}
    into = decode_pair(sample, maps=("depth",), out=row)
    assert "src_inst" not in into and "tgt_inst" not in into  # maps not asked for are not decoded
    assert np.shares_memory(into["src"], row["src"]) and np.shares_memory(into["tgt_depth"], row["tgt_depth"])
    for name in row:
        np.testing.assert_array_equal(row[name], pair[name])


def test_rays_start_at_the_target_camera_through_distinct_pixel_centres_with_their_colour_and_depth(tiny_pairs):
    sample = first_shard_samples(tiny_pairs)[0]
    pair = decode_pair(sample)
    add_rays(pair, 64, np.random.default_rng(0))
    u, v = pair["rays_uv"].T
    assert pair["rays_uv"].dtype == np.int64 and len(set(zip(u.tolist(), v.tolist()))) == 64
    assert u.min() >= 0 and v.min() >= 0 and u.max() < 48 and v.max() < 48
    K, T = pair["K_tgt"].astype(np.float64), pair["tgt_cam2world"].astype(np.float64)
    through = (np.linalg.inv(K) @ np.stack([u + 0.5, v + 0.5, np.ones(64)])).T @ T[:3, :3].T
    for name in ("rays_o", "rays_d", "rays_rgb", "rays_depth"):
        assert pair[name].dtype == np.float32, name
    np.testing.assert_allclose(pair["rays_o"], np.tile(T[:3, 3], (64, 1)), atol=1e-6)
    np.testing.assert_allclose(pair["rays_d"], through / np.linalg.norm(through, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(pair["rays_rgb"], pair["tgt"][v, u] / 255.0, rtol=1e-6)
    np.testing.assert_allclose(pair["rays_depth"], pair["tgt_depth"][v, u] * 0.001, rtol=1e-6)
    with pytest.raises(ValueError, match="2305 rays per pair is more than its target image's 48 x 48 = 2304 pixels"):
        add_rays(decode_pair(sample), 2305, np.random.default_rng(0))


def test_undecodable_bytes_a_missing_field_and_an_image_of_another_size_are_told_apart(tiny_pairs):
    sample = first_shard_samples(tiny_pairs)[0]
    where = f"{sample['__url__']}: sample {sample['__key__']}"
    with pytest.raises(CorruptSample, match=f"^{re.escape(where)}: "):
        decode_pair({**sample, "tgt.jpg": zero_tail(sample["tgt.jpg"])})
    with pytest.raises(CorruptSample, match=f"^{re.escape(where)}: "):
        decode_pair({**sample, "json": b"{"})
    with pytest.raises(CorruptSample, match=f"^{re.escape(where)} lacks its tgt field$"):
        decode_pair({k: v for k, v in sample.items() if k != "tgt.jpg"})
    with pytest.raises(MixedSizes) as e:
        decode_pair(sample, out={"src": np.empty((24, 24, 3), np.uint8)})
    assert (e.value.name, e.value.found) == ("src", "(48, 48, 3) uint8")


def set_entry(name, row, column, value):
    return lambda record: record[name][row].__setitem__(column, value)


def scale_rotation(name, by):
    def edit(record):
        for row in record[name][:3]:
            row[:3] = [v * by for v in row[:3]]
    return edit


def flip_x_axis(record):  # a reflection: determinant -1, columns still orthonormal
    for row in record["src_cam2world"]:
        row[0] = -row[0]


@pytest.mark.parametrize("edit, says", [
    (set_entry("tgt_cam2world", 0, 3, 1e300), r"tgt_cam2world: camera centre \(1e\+300, .*\) farther than 1e\+06 from the origin"),
    (set_entry("src_cam2world", 2, 3, -2e6), r"src_cam2world: camera centre \(.*, -2e\+06\) farther than 1e\+06"),
    (set_entry("src_cam2world", 0, 0, 1e39), r"src_cam2world: rotation not orthonormal with determinant \+1 \(R\^T R differs from identity by 1e\+78"),  # inf as float32
    (scale_rotation("tgt_cam2world", 1.01), r"tgt_cam2world: rotation not orthonormal .* by 0\.02, determinant 1\.03\)"),
    (flip_x_axis, r"src_cam2world: rotation not orthonormal with determinant \+1 \(.* by [0-9.e-]+, determinant -1\)"),
    (set_entry("tgt_cam2world", 3, 2, 1.0), r"tgt_cam2world: last row \[0\.0, 0\.0, 1\.0, 1\.0\], not \[0, 0, 0, 1\]"),
    (set_entry("K_src", 0, 0, 0.0), r"K_src: focal lengths 0, 24 not in \(0, 1e\+06\]"),
    (set_entry("K_tgt", 1, 1, 1e300), r"K_tgt: focal lengths 24, 1e\+300 not in \(0, 1e\+06\]"),
    (set_entry("K_src", 0, 1, 0.5), r"K_src: intrinsics have skew \(0\.5, 0 off the diagonal\)"),
    (set_entry("K_tgt", 2, 2, 2.0), r"K_tgt: intrinsics' last row must be \[0, 0, 1\], got \[0\.0, 0\.0, 2\.0\]"),
    (set_entry("K_src", 0, 2, 97.0), r"K_src: principal point \(97, 24\) outside \[-48, 96\] x \[-48, 96\] \(its image is 48 x 48\)"),
    (set_entry("K_tgt", 1, 2, -48.5), r"K_tgt: principal point \(24, -48\.5\) outside"),
    (lambda record: record.update(K_tgt=[[1, 2, 3]]), r"K_tgt: not a 3x3 matrix of numbers"),
    (set_entry("K_src", 1, 2, "24"), r"K_src: not a 3x3 matrix of numbers"),
    (set_entry("K_src", 0, 1, None), r"K_src: intrinsics must be a finite 3x3 matrix .*nan"),  # null: NaN as float32
    (lambda record: record["src_cam2world"][1].append(0.0), r"src_cam2world: not a 4x4 matrix of numbers"),
    (set_entry("tgt_cam2world", 1, 0, None), r"tgt_cam2world: not a 4x4 matrix of numbers"),
], ids=["far pose 1e300", "far pose 2e6", "float32 inf in rotation", "scale", "reflection", "pose last row", "fx 0", "fy 1e300", "skew", "K last row", "cx past 2W", "cy below -H", "K 1x3", "K string", "K null skew", "pose row of 5", "pose None"])
def test_cameras_the_contract_cannot_mean_are_corrupt_naming_shard_key_field_and_what_is_wrong(tiny_pairs, edit, says):
    # Issue 27, item 4: a pose value of 1e300 loaded as inf and training blamed the learning rate.
    sample = first_shard_samples(tiny_pairs)[0]
    where = re.escape(f"{sample['__url__']}: sample {sample['__key__']}: ")
    with pytest.raises(CorruptSample, match=f"^{where}{says}"):
        decode_pair({**sample, "json": with_record(sample["json"], edit)})


def random_rotations(n, rng):
    """(n, 3, 3) rotations: Q of the QR of Gaussian matrices, signs fixed so that det is +1."""
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def test_poses_are_held_to_orthonormal_with_determinant_one_as_numpy_measures_them(tiny_pairs):
    # The check works on the record's numbers as plain floats; numpy's R^T R and determinant are
    # the reference: rotations off by float32 rounding or 1e-4 pass, a determinant of -1, a
    # scale or a shear of 1e-2 are refused.
    rng = np.random.default_rng(0)
    sample = first_shard_samples(tiny_pairs)[0]
    record = json.loads(sample["json"])

    def decodes(R):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, rng.uniform(-1e5, 1e5, 3)
        try:
            decode_pair({**sample, "json": json.dumps({**record, "src_cam2world": pose.tolist()}).encode()})
            return True
        except CorruptSample as e:
            assert "src_cam2world: rotation not orthonormal" in str(e)
            return False

    for R in random_rotations(50, rng):
        deviation = lambda M: np.abs(M.T @ M - np.eye(3)).max()
        rounded = R.astype(np.float32).astype(np.float64)
        off = R + rng.uniform(-3e-5, 3e-5, (3, 3))
        assert 0 < deviation(rounded) < 1e-6 and deviation(off) < 2e-4
        assert decodes(R) and decodes(rounded) and decodes(off)
        reflected = R * [-1, 1, 1]
        sheared = R @ (np.eye(3) + np.triu(rng.uniform(-1, 1, (3, 3)), 1) * 2e-2)
        assert np.linalg.det(reflected) < 0 and deviation(sheared) > 2e-3
        assert not decodes(reflected) and not decodes(sheared) and not decodes(R * 1.01)


def test_cameras_as_ingest_and_verify_accept_them_decode(tiny_pairs):
    # The checks refuse only what the contract cannot mean: a skew check_pinhole lets through, a
    # last row a hair off, a principal point on the edge of its range, a pose far out but within
    # 1e6 all decode as they are (float32).
    sample = first_shard_samples(tiny_pairs)[0]
    edits = [set_entry("K_src", 0, 1, 1e-9), set_entry("src_cam2world", 3, 3, 1 + 1e-4), set_entry("K_tgt", 0, 2, -48.0),
             set_entry("K_tgt", 1, 2, 96.0), set_entry("tgt_cam2world", 1, 3, -1e6)]
    text = sample["json"]
    for edit in edits:
        text = with_record(text, edit)
    pair = decode_pair({**sample, "json": text})
    record = json.loads(text)
    for name in ("K_src", "K_tgt", "src_cam2world", "tgt_cam2world"):
        np.testing.assert_array_equal(pair[name], np.array(record[name], np.float32))

"""The lean tar writer and reader against Python's tarfile and WebDataset."""

import hashlib
import io
import tarfile

import pytest
import webdataset as wds

from nrc_data.contract.tar import (
    TarFormatError,
    TarShardWriter,
    _tarfile_header,
    count_samples,
    iter_samples_in,
    split_member_name,
    ustar_header,
)


def members_of(data, where="tar"):
    """(name, data offset, size) of each member, as iter_samples_in groups them."""
    return [(f"{key}.{field}", offset, size) for key, members in iter_samples_in(data, where)
            for field, offset, size in members]


def make_tar(members):
    buf = io.BytesIO()
    writer = TarShardWriter(buf)
    offsets = [writer.add(name, data) for name, data in members]
    writer.close()
    return buf.getvalue(), offsets, writer


MEMBERS = [("s000000_v00_t0000.rgb.jpg", b"x" * 700), ("s000000_v00_t0000.json", b"{}"),
           ("s000000_v00_t0001.rgb.jpg", b"y" * 512), ("s000000_v00_t0001.json", b"[]")]


def test_tarfile_reads_what_we_write_and_offsets_point_at_the_data():
    data, offsets, writer = make_tar(MEMBERS)
    with tarfile.open(fileobj=io.BytesIO(data)) as tf:
        assert [(m.name, tf.extractfile(m).read()) for m in tf.getmembers()] == MEMBERS
    for (name, payload), off in zip(MEMBERS, offsets):
        assert data[off:off + len(payload)] == payload
    assert writer.offset == len(data)
    assert writer.sha256.hexdigest() == hashlib.sha256(data).hexdigest()


def test_members_written_together_are_the_bytes_of_members_written_one_by_one():
    data, offsets, _ = make_tar(MEMBERS)
    buf = io.BytesIO()
    writer = TarShardWriter(buf)
    together = writer.add_members(MEMBERS[:3]) + writer.add_members(MEMBERS[3:])
    writer.close()
    assert buf.getvalue() == data and together == offsets
    assert writer.sha256.hexdigest() == hashlib.sha256(data).hexdigest()


def test_webdataset_groups_our_members_by_key(tmp_path):
    data, _, _ = make_tar(MEMBERS)
    path = tmp_path / "a.tar"
    path.write_bytes(data)
    samples = list(wds.WebDataset(str(path), shardshuffle=False))
    assert [s["__key__"] for s in samples] == ["s000000_v00_t0000", "s000000_v00_t0001"]


def test_reader_groups_members_with_offsets_as_webdataset_does_and_catches_damage():
    data, offsets, _ = make_tar(MEMBERS)
    assert members_of(data) == [(n, o, len(d)) for (n, d), o in zip(MEMBERS, offsets)]
    assert [key for key, _ in iter_samples_in(data)] == ["s000000_v00_t0000", "s000000_v00_t0001"]
    damaged = bytearray(data)
    damaged[10] ^= 0xFF  # inside the first header's name
    with pytest.raises(TarFormatError, match="checksum"):
        members_of(bytes(damaged))
    with pytest.raises(TarFormatError, match="truncated|past the end"):
        members_of(data[:1500])


def test_samples_are_counted_all_or_those_holding_a_given_member(tmp_path):
    # The loader counts a plain tar's pairs so: a README.txt among them is no pair (issue 27, item 12).
    path = tmp_path / "a.tar"
    path.write_bytes(make_tar([("README.txt", b"hi"), *MEMBERS, ("s000000_v00_t0002.txt", b"")])[0])
    assert count_samples(path) == 4
    assert count_samples(path, {"json", "rgb.jpg"}) == 2 and count_samples(path, {"txt"}) == 2


def test_in_memory_reader_agrees_with_tarfile_and_yields_up_to_the_damage():
    long_name = "d" * 60 + "/" + "y" * 90 + ".json"  # stored with a ustar prefix
    data, _, _ = make_tar(MEMBERS + [(long_name, b"{}")])
    with tarfile.open(fileobj=io.BytesIO(data)) as tf:
        expected = [(m.name, m.offset_data, m.size) for m in tf.getmembers()]
    assert members_of(data) == expected
    header_3 = expected[3][1] - 512  # the second sample's json
    for where, flip in [(header_3 + 10, "checksum"), (header_3 + 125, "checksum"), (header_3 + 150, "checksum")]:
        damaged = bytearray(data)
        damaged[where] ^= 0xFF  # name, size or checksum field of the fourth header
        seen = []
        with pytest.raises(TarFormatError, match=flip):
            seen.extend(key for key, _ in iter_samples_in(bytes(damaged), "a.tar"))
        assert seen == ["s000000_v00_t0000"]  # the sample the damage lies in is left out
    with pytest.raises(TarFormatError, match="truncated|past the end"):
        members_of(data[:1500])
    bad_size = bytearray(data)
    bad_size[header_3 + 124:header_3 + 136] = b"zzzzzzzzzzz\0"
    fix = sum(bad_size[header_3:header_3 + 148]) + 256 + sum(bad_size[header_3 + 156:header_3 + 512])
    bad_size[header_3 + 148:header_3 + 156] = b"%06o\0 " % fix  # a valid header with a bad size
    with pytest.raises(TarFormatError, match="bad size field"):
        members_of(bytes(bad_size))


@pytest.mark.parametrize("size_field", [b"-0000001000\0", b"+0000001000\0", b"0000000009\0\0", b"\x80" + bytes(11)])
def test_a_size_field_that_is_not_octal_digits_is_refused_even_with_a_valid_checksum(size_field):
    # A negative size (int() takes a sign) would send the walk backwards, forever.
    data, _, _ = make_tar(MEMBERS)
    damaged = bytearray(data)
    damaged[124:136] = size_field
    damaged[148:156] = b"%06o\0 " % (sum(damaged[:148]) + 256 + sum(damaged[156:512]))
    with pytest.raises(TarFormatError, match="bad size field"):
        members_of(bytes(damaged))


def test_split_member_name_follows_webdataset():
    assert split_member_name("p000000001.src_depth.png") == ("p000000001", "src_depth.png")
    assert split_member_name("dir/s000001_v02_t0003.json") == ("dir/s000001_v02_t0003", "json")
    assert split_member_name("a.b/c.JPG") == ("a.b/c", "jpg")
    assert split_member_name("dir/.hidden") == ("dir/", "hidden")
    for left_out in ("README", ".hidden", "__meta__", "__meta__/info.json", "__a.b__", "dir/noext"):
        assert split_member_name(left_out) is None
    assert split_member_name("dir/__x__.json") == ("dir/__x__", "json")


def wds_samples(path):
    return [(s["__key__"], {k: v for k, v in s.items() if not k.startswith("__")})
            for s in wds.WebDataset(str(path), shardshuffle=False)]


def ours(data):
    return [(key, {field: data[o:o + n] for field, o, n in members}) for key, members in iter_samples_in(data)]


def test_tars_of_other_writers_read_as_webdataset_reads_them(tmp_path):
    # WebDataset's own TarWriter writes a pax header before every member (its float mtimes);
    # tarfile's GNU format writes long names as extra members; directories, hidden and
    # extension-less files are left out by WebDataset, upper-case extensions lower-cased.
    path = tmp_path / "wds.tar"
    with wds.TarWriter(str(path)) as writer:
        for i in range(3):
            writer.write({"__key__": f"sample{i:03d}", "json": b'{"i": %d}' % i, "src.jpg": bytes(600 + i)})
    assert ours(path.read_bytes()) == wds_samples(path) and len(wds_samples(path)) == 3
    long_dir = "d" * 120
    for fmt in (tarfile.GNU_FORMAT, tarfile.PAX_FORMAT, tarfile.USTAR_FORMAT):
        path = tmp_path / f"other-{fmt}.tar"
        with tarfile.open(path, "w", format=fmt) as tf:
            names = ["dir/", "dir/a.JSON", "dir/a.src.jpg", "README", "dir/.hidden", "dir/b.json", "__meta__"]
            if fmt != tarfile.USTAR_FORMAT:
                names += [f"{long_dir}/c.json", f"{long_dir}/c.tgt.png"]
            for name in names:
                info = tarfile.TarInfo(name.rstrip("/"))
                if name.endswith("/"):
                    info.type = tarfile.DIRTYPE
                    tf.addfile(info)
                else:
                    body = name.encode() * 3
                    info.size, info.mtime = len(body), 1.5  # a float mtime: a pax record
                    tf.addfile(info, io.BytesIO(body))
        expected = wds_samples(path)
        assert ours(path.read_bytes()) == expected
        keys = ["dir/a", "dir/", "dir/b"] + ([f"{long_dir}/c"] if fmt != tarfile.USTAR_FORMAT else [])
        assert [key for key, _ in expected] == keys and set(expected[0][1]) == {"json", "src.jpg"}


@pytest.mark.parametrize("name,size", [("a.json", 0), ("p000000001.src_depth.png", 12345), ("x" * 100, 8 ** 11 - 1),
                                       ("d" * 60 + "/" + "y" * 90, 7)])
def test_fast_header_is_byte_identical_to_tarfiles(name, size):
    assert ustar_header(name, size) == _tarfile_header(name, size)


def test_a_pax_size_that_is_not_ascii_digits_is_a_tar_format_error():
    for size in ("\u00b2", "\u0665", "-1", "1e3"):
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tf:
            info = tarfile.TarInfo("a.json")
            info.size, info.pax_headers = 2, {"size": size}
            tf.addfile(info, io.BytesIO(b"{}"))
        with pytest.raises(TarFormatError, match="pax size"):
            members_of(buf.getvalue())

"""A lean tar writer and reader for WebDataset shards.

The writer emits plain ustar members with fixed metadata (mtime 0, root, mode 0644), so a shard's
bytes depend only on its content, and it reports where each member's data starts, which the
Parquet indexes record so that one ``pread`` reads a field. The reader walks the headers
without Python's ``tarfile`` (several times faster) and checks each header's checksum.
"""

from __future__ import annotations

import hashlib
import mmap
import re
import tarfile
from typing import BinaryIO, Collection, Iterator

import numpy as np

BLOCK = 512
_PADDING = _ZERO_BLOCK = bytes(BLOCK)


class TarFormatError(ValueError):
    """A tar file that is truncated, corrupt or holds members this reader does not support."""


def _header_template() -> tuple[bytes, bytes, int]:
    """The parts of a ustar header around the name and size fields, and their byte sum."""
    mid = b"0000644\x000000000\x000000000\x00"  # mode, uid, gid (bytes 100..124)
    tail = bytearray(BLOCK - 136)  # bytes 136..512
    tail[0:12] = b"00000000000\x00"  # mtime
    tail[12:20] = b"        "  # checksum, counted as spaces
    tail[20:21] = b"0"  # regular file
    tail[121:129] = b"ustar\x0000"
    tail[129:133] = tail[161:165] = b"root"  # uname, gname
    return mid, bytes(tail), sum(mid) + sum(tail)


_MID, _TAIL, _TEMPLATE_SUM = _header_template()


def ustar_header(name: str, size: int) -> bytes:
    """The 512-byte ustar header of a regular file (mode 0644, root, mtime 0), byte for byte as
    tarfile writes it, from a template: tarfile's own takes ~30 us, as long as copying the data."""
    encoded = name.encode()
    if len(encoded) > 100:
        return _tarfile_header(name, size)
    size_field = b"%011o\x00" % size
    checksum = _TEMPLATE_SUM + sum(encoded) + sum(size_field)
    tail = _TAIL[:12] + b"%06o\x00 " % checksum + _TAIL[20:]
    return encoded.ljust(100, b"\x00") + _MID + size_field + tail


def _tarfile_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, 0, 0o644
    info.uname = info.gname = "root"
    return info.tobuf(format=tarfile.USTAR_FORMAT)


class TarShardWriter:
    """Append members to an open binary file; track bytes written and their sha256."""

    def __init__(self, fileobj: BinaryIO):
        self._f = fileobj
        self.offset = 0
        self.sha256 = hashlib.sha256()

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self.sha256.update(data)
        self.offset += len(data)

    def add(self, name: str, data: bytes) -> int:
        """Write one member; return the offset of its first data byte."""
        return self.add_members([(name, data)])[0]

    def add_members(self, members: list[tuple[str, bytes]]) -> list[int]:
        """Write members (name, bytes-like) in one write; return where each one's data starts."""
        parts, offsets, offset = [], [], self.offset
        for name, data in members:
            n = len(data)
            parts += (ustar_header(name, n), data, _PADDING[: -n % BLOCK])
            offsets.append(offset + BLOCK)
            offset += BLOCK + n + (-n % BLOCK)
        self._write(b"".join(parts))
        return offsets

    def close(self) -> None:
        """End the archive with the two zero blocks tar requires."""
        self._write(b"\0" * (2 * BLOCK))


def _checksum_error(block: bytes, actual: int, where: str) -> TarFormatError | None:
    """The error, if any, of a header (``block`` starts with it) whose bytes sum to ``actual``."""
    stored = block[148:156].split(b"\0", 1)[0].strip()
    try:
        checksum = int(stored or b"0", 8)
    except ValueError:
        return TarFormatError(f"{where}: bad header checksum field")
    if checksum != actual:
        return TarFormatError(f"{where}: header checksum mismatch (corrupt header)")
    return None


def _header_sum(block: bytes) -> int:
    """The checksum a header should carry: its bytes, the checksum field counted as spaces."""
    return sum(block[:148]) + 8 * 32 + sum(block[156:])


def _parse_fields(block: bytes, where: str) -> tuple[bytes, str, int]:
    """Type flag, name and size of a header."""
    name = _decode_name(block[0:100].split(b"\0", 1)[0], where)
    prefix = _decode_name(block[345:500].split(b"\0", 1)[0], where)
    if prefix:
        name = f"{prefix}/{name}"
    return block[156:157], name, _parse_size(block[124:136], where, name)


def _pax_records(data: bytes, where: str) -> dict[str, str]:
    """The records ("LENGTH key=value\\n") of a pax extended header."""
    records, pos = {}, 0
    while pos < len(data) and data[pos] != 0:
        space = data.find(b" ", pos)
        try:
            length = int(data[pos:space])
            key, _, value = data[space + 1:pos + length - 1].partition(b"=")
            records[key.decode()] = value.decode()
        except (ValueError, UnicodeDecodeError):
            raise TarFormatError(f"{where}: bad pax extended header") from None
        if length <= 0:
            raise TarFormatError(f"{where}: bad pax extended header")
        pos += length
    return records


def _parse_size(field: bytes, where: str, name: str) -> int:
    """The size field: octal digits up to a NUL or space. Anything else (a sign, base-256, a
    damaged digit) is an error: a negative size would send the walk backwards forever."""
    digits = field.split(b"\0", 1)[0].strip(b" ")
    if digits and not (digits.isdigit() and b"8" not in digits and b"9" not in digits):
        raise TarFormatError(f"{where}: bad size field in header of {name!r}")
    return int(digits or b"0", 8)


def _decode_name(raw: bytes, where: str) -> str:
    try:
        return raw.decode()
    except UnicodeDecodeError:
        raise TarFormatError(f"{where}: member name is not UTF-8") from None


def _plain_fields(buf: bytes, pos: int) -> tuple[str, int] | None:
    """Name and size of the header at ``pos`` in the common case (a plain file, no name prefix,
    11 octal digits of size), read in place; None for ``_parse_fields`` to sort out."""
    size = buf[pos + 124:pos + 135]
    if buf[pos + 156] not in (48, 0) or buf[pos + 345] != 0 or not size.isdigit() or buf[pos + 135] not in (0, 32):
        return None
    end = buf.find(b"\0", pos, pos + 100)
    try:
        return buf[pos:end if end >= 0 else pos + 100].decode(), int(size, 8)
    except (UnicodeDecodeError, ValueError):  # not UTF-8, or an 8 or 9 among the digits
        return None


Members = list[tuple[str, int, int]]  # a sample's (field, first data byte, size)


def iter_samples_in(buf: bytes, where: str = "tar") -> Iterator[tuple[str, Members]]:
    """The samples of a whole tar held in memory, in order: consecutive members grouped by key
    as WebDataset does (``split_member_name``), each as (key, [(field, offset, size)]).

    Walks the headers reading the fields of plain ones in place (pax and GNU long names, as
    WebDataset's own writer makes, read too; directories and links left out, as WebDataset
    does), then checks all their checksums in one numpy pass (per header in Python, the walk
    took a third of the loader's overhead), then yields; a damaged header is reported after
    the complete samples before it (TarFormatError)."""
    samples: list[tuple[str, Members]] = []
    starts: list[int] = []  # per sample, the index in ``heads`` of its first member's header
    heads: list[int] = []
    error, key, extended = None, None, {}
    pos, end = 0, len(buf)
    while True:
        if pos + BLOCK > end:
            error = TarFormatError(f"{where}: truncated (no end-of-archive marker)")
            break
        if buf[pos] == 0 and buf[pos:pos + BLOCK] == _ZERO_BLOCK:
            break
        data = pos + BLOCK
        fields = None if extended else _plain_fields(buf, pos)
        if fields is None:
            try:
                typeflag, name, size = _full_header(buf, pos, extended, where)
            except TarFormatError as e:
                error = e
                break
        else:
            typeflag, (name, size) = b"0", fields
        if data + size > end:
            error = TarFormatError(f"{where}: member {name!r} runs past the end of the file")
            break
        heads.append(pos)
        pos = data + size + (-size % BLOCK)
        if typeflag not in _FILES:  # an extended header, a directory, a link
            continue
        split = split_member_name(name)
        if split is None:
            continue
        if split[0] != key:
            key, members = split[0], []
            samples.append((key, members))
            starts.append(len(heads) - 1)
        members.append((split[1], data, size))
    bad = _first_bad_checksum(buf, heads, where)
    if bad is not None:
        error, good = bad[1], bad[0]
    else:
        good = len(heads)
    for i, sample in enumerate(samples):
        if error is not None and (i + 1 == len(samples) or starts[i + 1] >= good):
            raise error  # the sample next to the damage may lack members: left out
        yield sample
    if error is not None:
        raise error


def _full_header(buf: bytes, pos: int, extended: dict[str, str], where: str) -> tuple[bytes, str, int]:
    """(typeflag, name, size) of the header at ``pos`` that ``_plain_fields`` does not read: a pax
    or GNU long-name header adds to ``extended`` what it says about the next member, whose own
    header takes it (and clears it). TarFormatError for a damaged header, its checksum's first."""
    at, data = f"{where} at byte {pos}", pos + BLOCK
    try:
        typeflag, name, size = _parse_fields(buf[pos:pos + BLOCK], at)
        if typeflag in _EXTENDED and data + size <= len(buf):  # about the next member
            extended.update(_pax_records(buf[data:data + size], at) if typeflag == b"x" else
                            {"path": _decode_name(buf[data:data + size].split(b"\0", 1)[0], at)})
        elif typeflag not in _EXTENDED:
            name, size = extended.get("path", name), _pax_size(extended, size, at)
            extended.clear()
    except TarFormatError as e:  # a corrupt header says so before its fields do
        block = buf[pos:pos + BLOCK]
        raise (_checksum_error(block, _header_sum(block), at) or e) from None
    return typeflag, name, size


def count_samples(path, holding: Collection[str] | None = None) -> int:
    """The samples of a tar file that ``iter_samples_in`` yields (those before any damage), or
    those only that hold a member of ``holding`` (fields), from its headers only: the file is
    mapped, not read, so its data pages are never copied (as wids counts plain WebDataset
    shards)."""
    with open(path, "rb") as f:
        if f.seek(0, 2) == 0:
            return 0  # mmap refuses an empty file; it holds no sample either
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            n = 0
            try:
                for _, members in iter_samples_in(buf, str(path)):
                    n += holding is None or any(field in holding for field, _, _ in members)
            except TarFormatError:
                pass  # the reader reports the damage when it gets there
            return n


_FILES = (b"0", b"\0", b"7")  # regular and contiguous files
_EXTENDED = (b"x", b"L")  # pax extended header, GNU long name: both about the next header
# (pax global headers "g", GNU long link names "K" and the like are skipped as non-files)


def _pax_size(extended: dict[str, str], size: int, where: str) -> int:
    if "size" not in extended:
        return size
    value = extended["size"]
    if not (value.isascii() and value.isdigit()):
        raise TarFormatError(f"{where}: bad pax size {value!r}")
    return int(value)


_OCTAL = 8 ** np.arange(5, -1, -1)


def _first_bad_checksum(buf: bytes, heads: list[int], where: str) -> tuple[int, TarFormatError] | None:
    """(index, error) of the first header at ``heads`` with a wrong checksum, or None. Fields in
    the usual form (six octal digits, NUL, space) are checked at once; others one by one."""
    if not heads:
        return None
    h = np.frombuffer(b"".join([buf[p:p + BLOCK] for p in heads]), np.uint8).reshape(-1, BLOCK)
    actual = h[:, :148].sum(1, dtype=np.int64) + h[:, 156:].sum(1, dtype=np.int64) + 8 * 32
    digits = h[:, 148:154].astype(np.int64) - 48
    usual = ((digits >= 0) & (digits <= 7)).all(1) & (h[:, 154] == 0) & (h[:, 155] == 32)
    for i in np.flatnonzero(~(usual & (digits @ _OCTAL == actual))).tolist():
        bad = _checksum_error(buf[heads[i]:heads[i] + 156], int(actual[i]), f"{where} at byte {heads[i]}")
        if bad:
            return i, bad
    return None


_KEY_AND_FIELD = re.compile(r"^((?:.*/|)[^.]+)[.]([^/]*)$")  # webdataset's base_plus_ext
_META = re.compile(r"__[^/]*__($|/)")  # and its skip_meta


def split_member_name(name: str) -> tuple[str, str] | None:
    """WebDataset's grouping: the key is the name up to the first dot after its last slash
    (a key that is a directory, "dir/" of "dir/.x", included), the field the rest, lower-cased;
    None for names WebDataset leaves out (no such dot, or ``__meta__`` files and folders)."""
    if name.startswith("__") and (_META.match(name) or ("/" not in name and name.endswith("__"))):
        return None
    if "/" not in name:  # the common case, without the regular expression
        stem, dot, field = name.partition(".")
        if not (dot and stem):
            return None
        return stem, field if field.islower() else field.lower()
    match = _KEY_AND_FIELD.match(name)
    return (match.group(1), match.group(2).lower()) if match else None

"""A lean tar writer and reader for WebDataset shards.

The writer emits plain ustar members with fixed metadata (mtime 0, root, mode 0644), so a shard's
bytes depend only on its content, and it reports where each member's data starts, which the
Parquet indexes record so that one ``pread`` reads a field. The reader walks the headers
without Python's ``tarfile`` (several times faster) and checks each header's checksum.
"""

from __future__ import annotations

import hashlib
import tarfile
from typing import BinaryIO, Iterator, NamedTuple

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


class TarMember(NamedTuple):
    name: str
    offset: int  # first data byte
    size: int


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


def _parse_fields(block: bytes, where: str) -> tuple[str, int]:
    """Name and size of a header."""
    typeflag = block[156:157]
    if typeflag not in (b"0", b"\0"):
        raise TarFormatError(f"{where}: unsupported member type {typeflag!r}")
    name = _decode_name(block[0:100].split(b"\0", 1)[0], where)
    prefix = _decode_name(block[345:500].split(b"\0", 1)[0], where)
    if prefix:
        name = f"{prefix}/{name}"
    return name, _parse_size(block[124:136], where, name)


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


def iter_members(f: BinaryIO, where: str = "tar") -> Iterator[TarMember]:
    """Yield the regular-file members of a tar opened for reading, in order, without data
    (read whole: shards are tens of MB, and one walk serves files and streams alike)."""
    f.seek(0)
    return iter_members_in(f.read(), where)


def iter_members_in(buf: bytes, where: str = "tar") -> Iterator[TarMember]:
    """``iter_members`` over a whole tar held in memory (a shard read from a stream or URL).

    Walks the headers reading fields in place, then checks all their checksums in one numpy
    pass (summing each header in Python took half the time of reading a shard), then yields
    in order; a damaged header is reported where it lies, after the members before it."""
    members, error = [], None
    pos, end = 0, len(buf)
    while True:
        if pos + BLOCK > end:
            error = TarFormatError(f"{where}: truncated (no end-of-archive marker)")
            break
        if buf[pos] == 0 and buf[pos:pos + BLOCK] == _ZERO_BLOCK:
            break
        try:
            name, size = _parse_fields_in(buf, pos, where)
        except TarFormatError as e:  # a corrupt header says so before its fields do
            block = buf[pos:pos + BLOCK]
            error = _checksum_error(block, _header_sum(block), f"{where} at byte {pos}") or e
            break
        data_start = pos + BLOCK
        members.append(TarMember(name, data_start, size))
        if data_start + size > end:
            error = TarFormatError(f"{where}: member {name!r} runs past the end of the file")
            break
        pos = data_start + size + (-size % BLOCK)
    sums = _header_sums(buf, [m.offset - BLOCK for m in members])
    for member, actual in zip(members, sums.tolist()):
        at = member.offset - BLOCK
        bad = _checksum_error(buf[at:at + 156], actual, f"{where} at byte {at}")
        if bad:
            raise bad
        if member.offset + member.size <= end:
            yield member
    if error is not None:
        raise error


def _parse_fields_in(buf: bytes, pos: int, where: str) -> tuple[str, int]:
    """``_parse_fields`` of the header at ``pos``, reading the common case in place."""
    if buf[pos + 156] not in (48, 0) or buf[pos + 345] != 0:  # not a plain file, or a prefix
        return _parse_fields(buf[pos:pos + BLOCK], f"{where} at byte {pos}")
    name_end = buf.find(b"\0", pos, pos + 100)
    name = _decode_name(buf[pos:name_end if name_end >= 0 else pos + 100], f"{where} at byte {pos}")
    return name, _parse_size(buf[pos + 124:pos + 136], f"{where} at byte {pos}", name)


def _header_sums(buf: bytes, positions: list[int]) -> np.ndarray:
    """``_header_sum`` of the headers at ``positions``, at once."""
    headers = np.frombuffer(b"".join([buf[p:p + BLOCK] for p in positions]), np.uint8).reshape(-1, BLOCK)
    return headers[:, :148].sum(1, dtype=np.int64) + headers[:, 156:].sum(1, dtype=np.int64) + 8 * 32


def split_member_name(name: str) -> tuple[str, str]:
    """WebDataset's grouping: key is the basename up to its first dot, the rest the field."""
    directory, _, base = name.rpartition("/")
    stem, dot, field = base.partition(".")
    key = f"{directory}/{stem}" if directory else stem
    return key, field

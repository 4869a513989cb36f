"""The contract's fields and names: the field table (``FIELDS``: each per-pixel field's members,
codec, stored and batch types, index columns), what a pair sample calls the fields of its two
frames, and how samples and shards are keyed. Writers, readers, verify, the sharder and the
loader all take their names and their handling of each field from here.

A frame sample ``s000000_v00_t0000`` holds ``rgb.jpg`` (or ``rgb.png``), ``depth.png``,
``inst.png``, ``normal.png`` (each field's member, those the frame has) and ``json`` (its
record); the index has ``<field>_offset`` and ``<field>_size`` columns for each (an opt-in
field's, normal's, only in the index of a dataset that holds it). A pair sample
``p000000000`` holds each frame field of its source and target, ``src.jpg`` ``tgt.jpg``
``src_depth.png`` ``tgt_depth.png`` ``src_inst.png`` ``tgt_inst.png`` (``src_normal.png``
``tgt_normal.png``), and its own ``json``; in the pair index and in a loader batch the same
names without extension (``src``, ``tgt_depth``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .codecs import JPEG, PNG16, PNG16X3, Codec

# The contract's version, of every record and manifest written (schemas/*.schema.json); readers
# take every version in READ_VERSIONS. Version 2 added the frame record's `source` and
# `near_far`, the frame manifest's `sources` (each imported scene's source name, its videos'
# names and what the import dropped), and frame keys past t = 9999 (the t part grows past 4
# digits); version 1 datasets read unchanged. Version 3 added frames without a pose (a single
# image's import: NYU Depth v2): their record says `"posed": false` over an identity cam2world,
# their index rows `posed` false, their manifest `counts.unposed`. Only those records, and the
# manifest of a dataset holding one, are written as version 3: posed data keeps version 2's
# bytes (SCHEMA_VERSION), and no pair is ever unposed.
SCHEMA_VERSION = 2
UNPOSED_VERSION = 3
READ_VERSIONS = (1, 2, 3)
POSED = "posed"  # the record's key and the index's column saying a frame has no pose (false)
MAX_FRAMES_PER_VIDEO = 1_000_000  # t < this (the index's t is int32; a bound on typos, 9 hours at 30 fps)
MAX_VIDEOS = 100  # per scene: frame keys hold the video in 2 digits
MAX_PAIRS = 10**9  # pair ids < this: pair keys hold 9 digits
DEPTH_SCALE = 0.001  # metres per unit of depth.png (millimetres)
RECORD = "json"  # the member holding a sample's record, in frame and pair samples alike
SIDES = ("src", "tgt")  # a pair's input view and the novel view to reconstruct


@dataclass(frozen=True)
class Field:
    """One per-pixel field of a frame: how its member is stored and decoded, what a loader batch
    holds of it, and its index columns. Every writer, reader, check and loader stage takes a
    field's handling from here, so a new field is one entry of FIELDS (and a source making it)."""

    name: str
    """its member's name in a frame sample and its index columns' prefix"""
    extensions: tuple[str, ...]
    """its member's extensions by codec; nrc writes the first"""
    codec: Codec
    """what encodes its stored values into its member and decodes them (into a slab's row too)"""
    stored: str
    """the numpy dtype of its stored values"""
    channels: int
    """values per pixel: 1 is stored (H, W) and batched (B, H, W); C > 1 is stored (H, W, C) and
    batched channels first, (B, C, H, W)"""
    batch: str
    """its dtype (numpy's name, torch's alike) in a loader batch; a compact batch holds the stored
    values (channels first)"""
    scale: float | None = None
    """a batch holds (stored - zero) * scale (rgb in [0, 1], depth in metres); None: the stored
    values, cast (ids)"""
    zero: int = 0
    """the stored value meaning 0, which also means none (no depth, void)"""
    in_units: bool = False
    """a Frame holds (stored - zero) * scale too, as float (depth in metres); else its stored
    values (rgb uint8, ids uint16)"""
    record_scale: str | None = None
    """the frame record's key that says its scale in that frame (depth_scale), where the record
    says it"""
    is_map: bool = True
    """a map beside the colour image, which a sample may lack; the image (rgb) is in every sample"""
    opt_in: bool = False
    """made and read only where asked for by name (``collect --fields``, ``make_loader(maps=)``),
    its index columns only in the index of a dataset holding it; schema 1's fields (rgb, depth,
    inst) are made and read by default, their columns in every index (null where a frame lacks one)"""
    unit_length: bool = False
    """its values are unit vectors where it is not none (normals): verify checks their length"""

    def members(self) -> tuple[str, ...]:
        """Its member names in a frame sample: ``("rgb.jpg", "rgb.png")``."""
        return tuple(f"{self.name}.{ext}" for ext in self.extensions)

    def in_pair(self, side: str) -> str:
        """Its name for the ``side`` frame of a pair, in the pair index and a batch: ``src``, ``tgt_depth``."""
        return side if self is RGB else f"{side}_{self.name}"

    def pair_members(self, side: str) -> tuple[str, ...]:
        """Its member names in a pair sample: ``("src.jpg", "src.png")``, ``("tgt_depth.png",)``."""
        return tuple(f"{self.in_pair(side)}.{ext}" for ext in self.extensions)

    def stored_shape(self, height: int, width: int) -> tuple[int, ...]:
        """(H, W), or (H, W, C) for a field of C > 1 channels."""
        return (height, width) if self.channels == 1 else (height, width, self.channels)


RGB = Field("rgb", ("jpg", "png"), JPEG, "uint8", 3, "float32", scale=1 / 255, is_map=False)
DEPTH = Field("depth", ("png",), PNG16, "uint16", 1, "float32", scale=DEPTH_SCALE, in_units=True,
              record_scale="depth_scale")  # z-depth in millimetres, 0 = none; batched in metres
INST = Field("inst", ("png",), PNG16, "uint16", 1, "int64")  # instance ids, 0 = void
# Surface normals: the hit face's normal in the camera's OpenCV frame (x right, y down, z forward),
# unit length, facing the camera (n . ray < 0). Stored losslessly for 16 bits as an RGB PNG of
# 32768 + round(32767 n) per channel (x red, y green, z blue): 1 to 65535, and (32768, 32768,
# 32768) is exactly 0, no surface; (v - 32768) / 32767 reads them back.
NORMAL = Field("normal", ("png",), PNG16X3, "uint16", 3, "float32", scale=1 / 32767, zero=32768, in_units=True,
               opt_in=True, unit_length=True)
FIELDS = {f.name: f for f in (RGB, DEPTH, INST, NORMAL)}  # in their order within a sample
MAPS = tuple(name for name, f in FIELDS.items() if f.is_map)  # the per-pixel maps beside the colour image
DEFAULT_FIELDS = tuple(name for name, f in FIELDS.items() if not f.opt_in)  # what collect makes by default
DEFAULT_MAPS = tuple(name for name in MAPS if not FIELDS[name].opt_in)  # what the loader decodes by default

# A pair's fields by their pair name ("src_depth" -> DEPTH), and the names of a batch's images
# and maps; the cameras of a pair record with their shapes.
PAIR_FIELDS = {f.in_pair(side): f for f in FIELDS.values() for side in SIDES}
PAIR_IMAGES = tuple(RGB.in_pair(side) for side in SIDES)
PAIR_MAPS = {name: tuple(FIELDS[name].in_pair(side) for side in SIDES) for name in MAPS}
PAIR_CAMERAS = {**{f"K_{side}": (3, 3) for side in SIDES}, **{f"{side}_cam2world": (4, 4) for side in SIDES}}


def unread_version(record) -> str | None:
    """Why a record or manifest is not read for its ``schema_version`` (a version this nrc does
    not read: READ_VERSIONS), in words; None where it is read, or says no version (or is no
    JSON object): what else is wrong with it, its schema says."""
    version = record.get("schema_version") if isinstance(record, dict) else None
    if not isinstance(version, int) or isinstance(version, bool) or version in READ_VERSIONS:
        return None
    return f"schema_version {version!r}, this nrc reads {', '.join(map(str, READ_VERSIONS))} (a newer nrc wrote it?)"


def parse_field_names(text: str) -> tuple[str, ...]:
    """``"rgb, depth"`` to ("rgb", "depth") (the CLI's ``--fields``); the names are checked by the
    config that takes them."""
    return tuple(name.strip() for name in text.split(",") if name.strip())


def field_of_member(name: str) -> Field | None:
    """The field a frame or pair member is of (``depth.png``, ``tgt_depth.png``: DEPTH), or None."""
    stem = name.split(".")[0]
    return FIELDS.get(stem) or PAIR_FIELDS.get(stem)


def frame_members() -> set[str]:
    """Every member name a frame sample may hold."""
    return {m for f in FIELDS.values() for m in f.members()} | {RECORD}


def pair_members() -> set[str]:
    """Every member name a pair sample may hold."""
    return {m for f in FIELDS.values() for side in SIDES for m in f.pair_members(side)} | {RECORD}


def frame_key(scene: int, video: int, t: int) -> str:
    """``s000000_v00_t0000``: scene in 6 digits, video in 2, t in at least 4 (``t12345`` past
    9999, from schema version 2)."""
    return f"s{scene:06d}_v{video:02d}_t{t:04d}"


_FRAME_KEY = re.compile(r"s(\d{6})_v(\d{2})_t(\d{4,})")


def parse_frame_key(key: str) -> tuple[int, int, int]:
    """(scene, video, t) of a ``frame_key``; ValueError for a string that is not one."""
    match = _FRAME_KEY.fullmatch(key)
    if match is None:
        raise ValueError(f"{key!r} is not a frame key (s000000_v00_t0000)")
    return tuple(int(g) for g in match.groups())


def pair_key(pair_id: int) -> str:
    return f"p{pair_id:09d}"


def shard_name(scene: int) -> str:
    return f"frames-{scene:06d}"

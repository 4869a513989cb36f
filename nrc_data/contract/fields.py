"""The contract's fields and names: what a frame sample holds, what a pair sample calls the
fields of its two frames, and how samples and shards are keyed. Writers, readers, verify, the
sharder and the loader all take their names from here.

A frame sample ``s000000_v00_t0000`` holds ``rgb.jpg`` (or ``rgb.png``), ``depth.png``,
``inst.png`` and ``json`` (its record); the index has ``<field>_offset`` and ``<field>_size``
columns for each. A pair sample ``p000000000`` holds each frame field of its source and target,
``src.jpg`` ``tgt.jpg`` ``src_depth.png`` ``tgt_depth.png`` ``src_inst.png`` ``tgt_inst.png``,
and its own ``json``; in the pair index and in a loader batch the same names without
extension (``src``, ``tgt_depth``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# The contract's version, of every record and manifest written (schemas/*.schema.json); readers
# take every version in READ_VERSIONS. Version 2 added the frame record's `source` and
# `near_far`, the frame manifest's `sources` (each imported scene's source name, its videos'
# names and what the import dropped), and frame keys past t = 9999 (the t part grows past 4
# digits); version 1 datasets read unchanged.
SCHEMA_VERSION = 2
READ_VERSIONS = (1, 2)
MAX_FRAMES_PER_VIDEO = 1_000_000  # t < this (the index's t is int32; a bound on typos, 9 hours at 30 fps)
MAX_VIDEOS = 100  # per scene: frame keys hold the video in 2 digits
MAX_PAIRS = 10**9  # pair ids < this: pair keys hold 9 digits
DEPTH_SCALE = 0.001  # metres per unit of depth.png (millimetres)
RECORD = "json"  # the member holding a sample's record, in frame and pair samples alike
SIDES = ("src", "tgt")  # a pair's input view and the novel view to reconstruct


@dataclass(frozen=True)
class Field:
    """One per-pixel field of a frame."""

    name: str
    """its member's name in a frame sample and its index columns' prefix"""
    extensions: tuple[str, ...]
    """its member's extensions by codec; nrc writes the first"""
    stored: str
    """what the member decodes to"""
    batch: str
    """what a loader batch holds for it (per side of the pair)"""

    def members(self) -> tuple[str, ...]:
        """Its member names in a frame sample: ``("rgb.jpg", "rgb.png")``."""
        return tuple(f"{self.name}.{ext}" for ext in self.extensions)

    def in_pair(self, side: str) -> str:
        """Its name for the ``side`` frame of a pair, in the pair index and a batch: ``src``, ``tgt_depth``."""
        return side if self is RGB else f"{side}_{self.name}"

    def pair_members(self, side: str) -> tuple[str, ...]:
        """Its member names in a pair sample: ``("src.jpg", "src.png")``, ``("tgt_depth.png",)``."""
        return tuple(f"{self.in_pair(side)}.{ext}" for ext in self.extensions)


RGB = Field("rgb", ("jpg", "png"), "(H, W, 3) uint8 RGB", "(B, 3, H, W) float32 in [0, 1]")
DEPTH = Field("depth", ("png",), "(H, W) uint16 z-depth in millimetres, 0 = none", "(B, H, W) float32 metres")
INST = Field("inst", ("png",), "(H, W) uint16 instance ids, 0 = void", "(B, H, W) int64")
FIELDS = {f.name: f for f in (RGB, DEPTH, INST)}  # in their order within a sample
MAPS = (DEPTH.name, INST.name)  # the per-pixel maps beside the colour image, each optional

# A pair's fields by their pair name ("src_depth" -> DEPTH), and the names of a batch's images
# and maps; the cameras of a pair record with their shapes.
PAIR_FIELDS = {f.in_pair(side): f for f in FIELDS.values() for side in SIDES}
PAIR_IMAGES = tuple(RGB.in_pair(side) for side in SIDES)
PAIR_MAPS = {name: tuple(FIELDS[name].in_pair(side) for side in SIDES) for name in MAPS}
PAIR_CAMERAS = {**{f"K_{side}": (3, 3) for side in SIDES}, **{f"{side}_cam2world": (4, 4) for side in SIDES}}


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

"""The contract's fields and names: what a frame sample holds, and how samples and shards are keyed."""

from __future__ import annotations

DEPTH_SCALE = 0.001  # metres per unit of depth.png (millimetres)


FIELDS = ("rgb", "depth", "inst", "json")


def frame_key(scene: int, video: int, t: int) -> str:
    return f"s{scene:06d}_v{video:02d}_t{t:04d}"


def shard_name(scene: int) -> str:
    return f"frames-{scene:06d}"

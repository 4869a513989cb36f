"""The sharder's configuration: how pairs are drawn (windows or nearest views), the frame
step, the filters, splits, shard size, fields."""

from __future__ import annotations

from dataclasses import dataclass

from nrc_data.contract.fields import FIELDS, MAX_FRAMES_PER_VIDEO, MAX_PAIRS, RGB
from nrc_data.run.errors import MAX_SEED, ConfigError
from nrc_data.run.typed import check_range

DEFAULT_SPLIT = (("train", 0.9), ("val", 0.05), ("test", 0.05))
PAIRINGS = ("window", "nearest")


@dataclass(frozen=True)
class ShardConfig:
    pairing: str = "window"
    """how pairs are drawn: window (pairs of frames close in a video, drawn per sliding window)
    or nearest (every frame a target, its sources the views of its scene nearest in viewing
    direction, in any video or order)"""
    window: int = 5
    """window pairing: frames per sliding window (the paper: 5)"""
    stride: int = 1
    """window pairing: frames between window starts"""
    pairs_per_window: int = 1
    """window pairing: (source, target) pairs drawn per window"""
    pairs_per_frame: int = 1
    """nearest pairing: sources per target frame"""
    frame_step: int = 1
    """keep every N-th frame of each video before pairs are drawn"""
    max_angle: float | None = None
    """keep pairs whose optical axes differ by at most this many degrees"""
    min_baseline: float | None = None
    """keep pairs whose camera centres are at least this far apart (the dataset's units: metres
    for collected frames)"""
    min_covisibility: float | None = None
    """keep pairs where at least this fraction of target depth pixels is seen by the source"""
    split: tuple[tuple[str, float], ...] = DEFAULT_SPLIT
    """(name, fraction) per split; scenes are divided, never shared"""
    pairs_per_shard: int = 1000
    """pairs per output tar"""
    fields: tuple[str, ...] | None = None
    """frame fields to copy (rgb is always one); None: every field the frames have"""
    seed: int = 0
    every_split: bool = False
    """refuse a split with a positive fraction that gets no scene (the CLI's choice when `split`
    is given); False: warn"""

    def __post_init__(self):
        if self.pairing not in PAIRINGS:
            raise ConfigError("pairing", f"must be one of {', '.join(PAIRINGS)}, got {self.pairing!r}")
        frames = MAX_FRAMES_PER_VIDEO, "frames per video"
        for name, low, (high, why) in (("window", 2, frames), ("stride", 1, frames), ("frame_step", 1, frames),
                                       ("pairs_per_frame", 1, frames), ("pairs_per_window", 1, (MAX_PAIRS, "")),
                                       ("pairs_per_shard", 1, (MAX_PAIRS, "pair keys hold 9 digits")),
                                       ("seed", 0, (MAX_SEED, ""))):
            check_range(name, getattr(self, name), low, high, why)
        if self.pairs_per_window > self.window * (self.window - 1):
            raise ConfigError("pairs_per_window", f"{self.pairs_per_window} exceeds the {self.window * (self.window - 1)} "
                             f"ordered pairs of a window of {self.window}")
        self._check_pairing_reads_its_settings()
        if self.max_angle is not None and not 0 <= self.max_angle <= 180:
            raise ConfigError("max_angle", f"must be in [0, 180] degrees, got {self.max_angle}")
        if self.min_baseline is not None and not self.min_baseline >= 0:
            raise ConfigError("min_baseline", f"must be at least 0, got {self.min_baseline}")
        if self.min_covisibility is not None and not 0 <= self.min_covisibility <= 1:
            raise ConfigError("min_covisibility", f"must be in [0, 1], got {self.min_covisibility}")
        if self.fields is not None:
            unknown = [f for f in self.fields if f not in FIELDS]
            if unknown:
                raise ConfigError("fields", f": unknown field {unknown[0]!r} (choose from {', '.join(FIELDS)})")
            if RGB.name not in self.fields:
                raise ConfigError("fields", "must include rgb")

    def _check_pairing_reads_its_settings(self) -> None:
        """ConfigError for a setting of the other pairing set off its default (it would be
        ignored), as ingest refuses an option its format does not read."""
        other = ("pairs_per_frame",) if self.pairing == "window" else ("window", "stride", "pairs_per_window")
        for name in other:
            if getattr(self, name) != getattr(ShardConfig, name):
                reader = "nearest" if self.pairing == "window" else "window"
                raise ConfigError(name, f"applies to `pairing` {reader} only, not {self.pairing}")

    def record(self, fields: list[str]) -> dict:
        """The manifest's config: every argument the pairs depend on. The settings added after
        schema 1's (pairing, pairs_per_frame, frame_step, min_baseline) are recorded only when
        they are not their defaults, and a reader takes an absent one as its default: window
        pairings made as before keep their bytes; a nearest pairing records no window."""
        if self.pairing == "window":
            drawing = {"window": self.window, "stride": self.stride, "pairs_per_window": self.pairs_per_window}
        else:
            drawing = {"pairing": self.pairing, "pairs_per_frame": self.pairs_per_frame}
        added = {name: getattr(self, name) for name in ("frame_step", "min_baseline")
                 if getattr(self, name) != getattr(ShardConfig, name)}
        return {**drawing, **added, "max_angle": self.max_angle, "min_covisibility": self.min_covisibility,
                "split": dict(self.split), "seed": self.seed, "fields": fields,
                "pairs_per_shard": self.pairs_per_shard}

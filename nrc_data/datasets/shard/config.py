"""The sharder's configuration: windows, pairs per window, filters, splits, shard size, fields."""

from __future__ import annotations

from dataclasses import dataclass

from nrc_data.contract.fields import FIELDS, RGB
from nrc_data.run.errors import ConfigError

DEFAULT_SPLIT = (("train", 0.9), ("val", 0.05), ("test", 0.05))


@dataclass(frozen=True)
class ShardConfig:
    window: int = 5
    """frames per sliding window (the paper: 5)"""
    stride: int = 1
    """frames between window starts"""
    pairs_per_window: int = 1
    """(source, target) pairs drawn per window"""
    max_angle: float | None = None
    """keep pairs whose optical axes differ by at most this many degrees"""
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
        if self.window < 2:
            raise ConfigError("window", f"must be at least 2, got {self.window}")
        for name, low in (("stride", 1), ("pairs_per_window", 1), ("pairs_per_shard", 1), ("seed", 0)):
            if getattr(self, name) < low:
                raise ConfigError(name, f"must be at least {low}, got {getattr(self, name)}")
        if self.pairs_per_window > self.window * (self.window - 1):
            raise ConfigError("pairs_per_window", f"{self.pairs_per_window} exceeds the {self.window * (self.window - 1)} "
                             f"ordered pairs of a window of {self.window}")
        if self.max_angle is not None and not 0 <= self.max_angle <= 180:
            raise ConfigError("max_angle", f"must be in [0, 180] degrees, got {self.max_angle}")
        if self.min_covisibility is not None and not 0 <= self.min_covisibility <= 1:
            raise ConfigError("min_covisibility", f"must be in [0, 1], got {self.min_covisibility}")
        if self.fields is not None:
            unknown = [f for f in self.fields if f not in FIELDS]
            if unknown:
                raise ConfigError("fields", f": unknown field {unknown[0]!r} (choose from {', '.join(FIELDS)})")
            if RGB.name not in self.fields:
                raise ConfigError("fields", "must include rgb")

    def record(self, fields: list[str]) -> dict:
        """The manifest's config: every argument the pairs depend on."""
        return {"window": self.window, "stride": self.stride, "pairs_per_window": self.pairs_per_window,
                "max_angle": self.max_angle, "min_covisibility": self.min_covisibility,
                "split": dict(self.split), "seed": self.seed, "fields": fields,
                "pairs_per_shard": self.pairs_per_shard}

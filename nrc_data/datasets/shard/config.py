"""The sharder's configuration: how pairs are drawn (windows or nearest views), the frame
step, the filters, splits, shard size, fields."""

from __future__ import annotations

from dataclasses import dataclass

from nrc_data.contract.fields import FIELDS, MAX_FRAMES_PER_VIDEO, MAX_PAIRS, RGB
from nrc_data.contract.manifest import PAIR_CONFIG_DEFAULTS
from nrc_data.run.errors import MAX_SEED, ConfigError
from nrc_data.run.typed import check_ranges

DEFAULT_SPLIT = (("train", 0.9), ("val", 0.05), ("test", 0.05))
PAIRINGS = ("window", "nearest")


@dataclass(frozen=True)
class ShardConfig:
    """How ``shard`` draws, filters, splits and writes pairs. Each number's docstring states its
    range (after the help, which the command line shows); ``__post_init__`` checks them."""

    pairing: str = PAIR_CONFIG_DEFAULTS["pairing"]
    """window: pairs of frames close in a video; nearest: every frame a target, its sources the
    views of its scene nearest in viewing direction (unordered views, object captures)

    How pairs are drawn: window's per sliding window, nearest's from any video, in any order."""
    window: int = 5
    """window pairing: frames per sliding window

    The paper: 5; in [2, MAX_FRAMES_PER_VIDEO] (frames per video)."""
    stride: int = 1
    """window pairing: frames between window starts

    in [1, MAX_FRAMES_PER_VIDEO] (frames per video)"""
    pairs_per_window: int = 1
    """window pairing: (source, target) pairs drawn per window

    in [1, MAX_PAIRS]"""
    pairs_per_frame: int = 1
    """nearest pairing: sources per target frame

    in [1, MAX_FRAMES_PER_VIDEO] (frames per video)"""
    frame_step: int = PAIR_CONFIG_DEFAULTS["frame_step"]
    """keep every N-th frame of each video before pairs are drawn

    in [1, MAX_FRAMES_PER_VIDEO] (frames per video)"""
    max_angle: float | None = None
    """keep pairs whose optical axes differ by at most DEG degrees

    None: any angle; in [0, 180] (degrees)"""
    min_baseline: float | None = PAIR_CONFIG_DEFAULTS["min_baseline"]
    """keep pairs whose camera centres are at least M apart (in the dataset's units: metres for
    collected frames)

    None: any distance; in [0, inf)"""
    min_covisibility: float | None = None
    """keep pairs whose target depth is at least this fraction visible to the source

    The fraction of the target's pixels with depth that the source sees; None: any; in [0, 1]"""
    split: tuple[tuple[str, float], ...] = DEFAULT_SPLIT
    """fractions of scenes per split

    (name, fraction) per split; scenes are divided, never shared."""
    pairs_per_shard: int = 1000
    """pairs per output tar

    in [1, MAX_PAIRS] (pair keys hold 9 digits)"""
    fields: tuple[str, ...] | None = None
    """frame fields to copy

    Of the contract's FIELDS; rgb is always one; None: every field the frames have."""
    seed: int = 0
    """seed for pair drawing, splits and shuffling

    in [0, MAX_SEED]"""
    every_split: bool = False
    """refuse a split with a positive fraction that gets no scene (the CLI's choice when `split`
    is given); False: warn"""

    def __post_init__(self):
        if self.pairing not in PAIRINGS:
            raise ConfigError("pairing", f"must be one of {', '.join(PAIRINGS)}, got {self.pairing!r}")
        check_ranges(self)  # the ranges the docstrings state; below, what a range cannot say
        if self.pairs_per_window > self.window * (self.window - 1):
            raise ConfigError("pairs_per_window", f"{self.pairs_per_window} exceeds the {self.window * (self.window - 1)} "
                             f"ordered pairs of a window of {self.window}")
        self._check_pairing_reads_its_settings()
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
        they are not their defaults (PAIR_CONFIG_DEFAULTS), and a reader takes an absent one as
        its default: window pairings made as before keep their bytes; a nearest pairing records
        no window."""
        if self.pairing == "window":
            drawing = {"window": self.window, "stride": self.stride, "pairs_per_window": self.pairs_per_window}
        else:
            drawing = {"pairing": self.pairing, "pairs_per_frame": self.pairs_per_frame}
        added = {name: getattr(self, name) for name in ("frame_step", "min_baseline")
                 if getattr(self, name) != PAIR_CONFIG_DEFAULTS[name]}
        return {**drawing, **added, "max_angle": self.max_angle, "min_covisibility": self.min_covisibility,
                "split": dict(self.split), "seed": self.seed, "fields": fields,
                "pairs_per_shard": self.pairs_per_shard}

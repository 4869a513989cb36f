"""The settings of the evaluation commands, a dataclass each (fields documented: the command
line's help and defaults come from here; a number's docstring states its range, checked as
the dataclass is made), and the ablation's variants. Imports no torch."""

from __future__ import annotations

from dataclasses import dataclass

from nrc_data.run.typed import check_ranges

PROTOCOLS = ("paper", "all")  # as eval/protocol.py defines them (a test checks), for the command line's choices
EVAL_DEVICES = ("cpu", "cuda")

@dataclass
class EvalConfig:
    """What an evaluation reads and where it writes: a checkpoint's model on frames of a split."""

    checkpoint: str
    """a checkpoint written by nrc-model train"""
    frames: str
    """the frame dataset to evaluate on"""
    out: str
    """where the results go"""
    split_from: str | None = None
    """a pair dataset made from FRAMES: evaluate the scenes of its split; or NYU's splits.mat, for
    an nyu import: the images of its split (test: testNdxs, NYU's 654)"""
    split: str = "test"
    """the split of split_from whose scenes (or NYU images) are evaluated"""
    protocol: str = "paper"
    """paper: the paper's 20 largest categories plus floor and ceiling; all: every pixel with an instance"""
    max_frames: int | None = None
    """at most this many frames, evenly spaced; in [1, 2147483647]"""
    device: str = "cpu"
    """cpu or cuda"""
    seed: int = 0
    """seeds the baselines (k-means, random labels) and the object pairs drawn; in [0, 2147483647]"""

    def __post_init__(self):
        check_ranges(self)


@dataclass
class SegmentConfig(EvalConfig):
    kmeans_samples: int = 100_000
    """pixels the k-means on colour across frames is fitted on; in [1, inf)"""


@dataclass
class DepthOrderConfig(EvalConfig):
    pairs: int = 2000
    """object pairs to score; in [1, 2147483647]"""
    stride: int = 4
    """render depth at every stride-th pixel; in [1, 2147483647]"""


@dataclass
class SheetConfig(EvalConfig):
    """The codebook sheet (the paper's Figure 1)."""

    max_frames: int | None = 64
    """at most this many frames, evenly spaced; in [1, 2147483647]"""
    crops: int = 8
    """crops per code; in [1, inf)"""
    tile: int = 48
    """pixels of a crop on the sheet; in [1, inf)"""


@dataclass
class FeaturesConfig(EvalConfig):
    grid: int = 8
    """instance codes pooled to grid x grid; in [1, 2147483647]"""


@dataclass(frozen=True)
class Variant:
    name: str  # its directory under OUT
    label: str  # its row in the paper's Table 5
    learned_size: bool
    variation: bool


VARIANTS = (
    Variant("fixed", "NRC", learned_size=False, variation=False),
    Variant("learned", "NRC + Learned # of Codes", learned_size=True, variation=False),
    Variant("fixed_variation", "NRC + Variation Module", learned_size=False, variation=True),
    Variant("learned_variation", "NRC + Variation Module + Learned # of Codes", learned_size=True, variation=True),
)


@dataclass
class AblationConfig:
    shards: str
    """pair dataset directory (train split), as for nrc-model train"""
    frames: str
    """the frame dataset the pairs were made from, to evaluate on"""
    split_from: str
    """the pair dataset whose split scenes are evaluated"""
    out: str
    """ablation directory: ablation.json and a run directory per variant (rerun to resume)"""
    preset: str = "tiny"
    """model and training defaults of every row"""
    steps: int | None = None
    """optimizer steps per row (default: the preset's); exclusive with minutes; in [1, 2147483647]"""
    minutes: float | None = None
    """wall-clock training budget per row, instead of steps; in (0, inf)"""
    seed: int = 0
    """seeds training and evaluation, the same for every row; in [0, 2147483647]"""
    fixed_codes: int = 25
    """codebook size of the fixed rows (the paper: 25); in [1, 65536]"""
    workers: int = 2
    """loader worker processes of training; in [0, 1024]"""
    device: str = "auto"
    """auto, cpu or cuda, for training and evaluation"""
    split: str = "test"
    """the split of split_from whose scenes are evaluated"""
    protocol: str = "paper"
    """paper: the paper's 20 largest categories plus floor and ceiling; all: every pixel with an instance"""
    max_frames: int | None = None
    """evaluate at most this many frames, evenly spaced; in [1, 2147483647]"""

    def __post_init__(self):
        if self.steps is not None and self.minutes is not None:
            raise ValueError("steps and minutes are two budgets: give one, not both")
        check_ranges(self)

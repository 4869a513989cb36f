"""The configuration, one dataclass per part of the model and one for training, and the
presets (as data). Imports no torch: the command line reads its defaults here."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

from nrc_data.loading.order import SAMPLINGS
from nrc_data.run.errors import ConfigError
from nrc_data.run.fileio import read_json
from nrc_data.run.typed import check_ranges, from_dict


INPUT_NORMS = ("symmetric", "imagenet")  # EncoderConfig.input_norm's choices


@dataclass
class EncoderConfig:
    """The spatial encoder F (encoder.py): pixelNeRF's ResNet34 pyramid."""

    width: int = 64
    """channels of conv1 (ResNet34: 64); layer1..3 have width, 2 width, 4 width; in [1, inf)"""
    blocks: tuple[int, int, int] = (3, 4, 6)
    """basic blocks in layer1..3 (ResNet34: 3, 4, 6); each in [1, inf)"""
    input_norm: str = "symmetric"
    """how images in [0, 1] are scaled for conv1: "symmetric", x * 2 - 1 (pixelNeRF's, which it
    feeds its ImageNet ResNet too); "imagenet", (x - mean) / std with ImageNet's mean (0.485,
    0.456, 0.406) and std (0.229, 0.224, 0.225), as torchvision's and MoCo's ResNets were trained"""

    @property
    def out_channels(self) -> int:
        """d: conv1 + layer1 + layer2 + layer3 = 8 width (512 for ResNet34)."""
        return 8 * self.width

    def __post_init__(self):
        check_ranges(self)  # the ranges the docstrings state; below, what a range cannot say
        if len(self.blocks) != 3:
            raise ConfigError("blocks", f"must be three block counts, got {self.blocks}")
        if self.input_norm not in INPUT_NORMS:
            raise ConfigError("input_norm", f"must be 'symmetric' or 'imagenet', got {self.input_norm!r}")


@dataclass
class CodebookConfig:
    """The codebook (codebook.py): the categorical codes and the score s that sizes them."""

    max_codes: int = 128
    """capacity: the most codes that can ever be on; in [2, inf)"""
    learned_size: bool = True
    """learn the number of codes with the score s; False: a fixed codebook of fixed_codes"""
    fixed_codes: int = 25
    """codes of a fixed codebook (the paper's ablation default); at most max_codes where
    learned_size is False (a learned codebook does not read it; segment's masks hold a code in 16
    bits); in [1, 65536]"""
    lam: float = 10.0
    """lambda: code i is on when s > i^2 / lambda (not given in the paper); in (0, inf)"""
    init_score: float = 10.0
    """initial s: 9 codes on with lambda 10 (code i, counting from 1, is on when s > i^2 /
    lambda: the 10th needs s > 10) (not given in the paper); in (-inf, inf)"""
    score_weight: float = 1e-5
    """weight of s in the loss (the paper adds s; its scale relative to the L2 loss is not
    given). The what-if's gradient on s is of the order of 3e-5 a step (measured on the tiny
    preset: a mean-reduced L2 loss of ~0.01, over a code's share of the points), so a weight
    of 1e-3 (our first choice) outweighs any gain and only ever shrinks the codebook; in [0, inf)"""
    score_lr: float | None = 0.02
    """Adam learning rate of s; None: the model's. With lambda 10 the paper's ~54 codes need
    s near 290, and Adam moves a parameter by about its learning rate a step: at 1e-4 that
    is ~30 over the paper's 300k steps, so s needs a rate of its own to reach them (at 0.02,
    ~15k steps of steady gain); in (0, inf)"""
    seed_from: str = "features"
    """where a code starts when it joins the codebook: "features", a feature of the current
    batch picked as k-means++ does (far from the codes already there), so that it lies among
    features it can take; or "normal", N(0, 1) as the paper says, which lies far from the
    encoder's features (ReLU outputs: measured 10 away, 0.5 between the nearest two codes), so
    that a new code takes no feature and the what-if that lets s grow never engages"""
    reseed_after: int = 50
    """re-seed (as seed_from says) a code that no feature took for this many training passes
    (a step with a fine pass makes two); 0: never; in [0, inf)"""

    def __post_init__(self):
        check_ranges(self)  # the ranges the docstrings state; below, what a range cannot say
        if self.seed_from not in ("normal", "features"):
            raise ConfigError("seed_from", f"must be 'normal' or 'features', got {self.seed_from!r}")
        if not self.learned_size and not self.fixed_codes <= self.max_codes:
            raise ConfigError("fixed_codes", f"must be in 1..max_codes ({self.max_codes}), got {self.fixed_codes}")


@dataclass
class VariationConfig:
    """The variation module G (variation.py): categorical code to instance code."""

    enabled: bool = True
    """model intra-code variation (the paper's ablation turns it off)"""
    eps: float = 1.0
    """norm of the perturbation (not given in the paper); in (0, inf)"""
    hidden: int = 512
    """channels of G's hidden layers; in [1, inf)"""

    def __post_init__(self):
        check_ranges(self)


@dataclass
class DecoderConfig:
    """The conditional NeRF decoder H (decoder.py)."""

    hidden: int = 512
    """width of the MLP; in [1, inf)"""
    blocks: int = 3
    """residual blocks (the paper: a 3-layer decoder, hidden 512); in [1, inf)"""
    frequencies: int = 6
    """positional-encoding frequencies of the point (with the point itself); in [0, inf)"""
    view_dirs: bool = True
    """condition on the viewing direction"""

    def __post_init__(self):
        check_ranges(self)


@dataclass
class RenderConfig:
    """Volume rendering along the target rays (render.py, model.py)."""

    near: float = 0.4
    """metres from the target camera where rays start (the paper: 0.4); in [0, far)"""
    far: float = 5.5
    """metres where rays end (the paper: 5.5); in (near, inf)"""
    coarse: int = 64
    """stratified samples per ray; in [1, 2147483647]"""
    fine: int = 32
    """importance samples per ray from the coarse weights; 0: no fine pass; in [0, 2147483647]"""
    outside: str = "border"
    """points behind the source camera or outside its image: "border" decodes them from the
    border features (pixelNeRF); "empty" makes them empty space (sigma 0)"""

    def __post_init__(self):
        check_ranges(self)  # near in [0, far) and far past it, too
        if self.outside not in ("border", "empty"):
            raise ConfigError("outside", f"must be 'border' or 'empty', got {self.outside!r}")


@dataclass
class ModelConfig:
    """NRC's parts, a section each (model.py builds NRC from it)."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    codebook: CodebookConfig = field(default_factory=CodebookConfig)
    variation: VariationConfig = field(default_factory=VariationConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "model config") -> "ModelConfig":
        """The config of a dict of sections (as ``to_dict`` gives, or a JSON file's lists);
        ValueError naming ``where`` and the key for an unknown key or a value of the wrong type."""
        return from_dict(cls, d, where)


# Presets: "paper" is the paper's configuration (a GPU job); "tiny" trains on 2 CPU cores in
# minutes with a loss that visibly falls; "small", the CPU recipe of benchmarks/quality.py, is
# tiny's model seeing 8 source views a step (at 64 rays each, the same rays a step): of the
# choices tried on 2 cores (encoder width, learning rate, samples, resolution, batch, eps; see
# BENCHMARKS.md) the only one that scored better on categories, and that within the noise.
# A preset's "train" section sets every TrainConfig field that PRESET_FIELDS names.
TINY_MODEL = {
    "encoder": {"width": 8, "blocks": (1, 1, 1)},
    "codebook": {"max_codes": 32},
    "variation": {"hidden": 32},
    "decoder": {"hidden": 64, "blocks": 2, "frequencies": 4},
    "render": {"coarse": 16, "fine": 0},
}
TINY_TRAIN = {"batch_size": 4, "rays": 128, "lr": 1e-3, "steps": 300}
PRESETS: dict[str, dict] = {
    "paper": {
        "model": {},
        "train": {"batch_size": 4, "rays": 128, "lr": 1e-4, "steps": 300000},
    },
    "tiny": {
        "model": TINY_MODEL,
        "train": TINY_TRAIN,
    },
    "small": {
        "model": {**TINY_MODEL, "codebook": {"max_codes": 64}},
        "train": {"batch_size": 8, "rays": 64, "lr": 1e-3, "steps": 20000},
    },
}
PRESET_FIELDS = tuple(TINY_TRAIN)  # the TrainConfig fields a preset sets


def preset_model(name: str) -> ModelConfig:
    check_preset(name)
    return ModelConfig.from_dict(PRESETS[name]["model"])


def check_preset(name: str) -> None:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")


FLOAT32_MAX = float.fromhex("0x1.fffffep+127")  # float32's largest (torch.finfo(torch.float32).max)
MAX_SEED = 2**31 - 1  # what every generator seeded from it takes (OpenCV's, in segment's k-means, the least)
DEVICES = ("auto", "cpu", "cuda")


@dataclass
class TrainConfig:
    """The settings of a training run. The fields a preset sets (PRESET_FIELDS) default to the
    tiny preset's; ``resolve_config`` layers a preset, a resumed run's settings, a file and the
    command line."""

    shards: str = ""
    """pair dataset directory or URL (s3://, gs://, http(s)://; its train split), brace pattern,
    glob or shard URLs"""
    out: str = ""
    """run directory: config.json, metrics.jsonl, checkpoints/"""
    preset: str = "tiny"
    """model and training defaults: tiny (CPU, a minute), small (CPU, the category recipe) or paper (GPU)"""
    steps: int = TINY_TRAIN["steps"]
    """optimizer steps in all (a resumed run goes on to this count); in [1, 2147483647]"""
    batch_size: int = TINY_TRAIN["batch_size"]
    """pairs per step per rank; in [1, 2147483647]"""
    rays: int = TINY_TRAIN["rays"]
    """target rays per pair; in [1, 2147483647]"""
    lr: float = TINY_TRAIN["lr"]
    """Adam learning rate (the paper: 1e-4); in (0, 3.4028234663852886e38] (float32's largest)"""
    device: str = "auto"
    """auto, cpu or cuda"""
    amp: bool = False
    """bfloat16 autocast on CUDA"""
    seed: int = 0
    """seeds the model's weights, its samples and the loader's shuffle; in [0, 2147483647]"""
    workers: int = 2
    """loader worker processes per rank; in [0, 1024]"""
    sampling: str = "exact"
    """how the loader draws an epoch: exact (every pair once, in an order of the seed and epoch
    alone, the same on any workers and ranks, resumed to the batch) or resample (shards drawn
    with replacement)"""
    persistent_workers: bool = True
    """keep the loader's workers from one epoch to the next (the same batches, without a restart
    that re-imports and re-opens the shards every epoch)"""
    cache_dir: str | None = None
    """where shards from s3://, gs:// and http(s):// URLs are cached, shared by the machine's runs
    and ranks (default: ~/.cache/nrc/shards)"""
    cache_limit: int | None = None
    """bytes the shard cache may hold, least recently used shards evicted (default: no limit,
    refused where the shards outgrow the free disk); in [1, 9223372036854775807]"""
    checkpoint_every: int = 1000
    """steps between numbered checkpoints (checkpoints/last.pt is written with each); in [1, 2147483647]"""
    init_from: str | None = None
    """start the encoder from this file: an nrc checkpoint's encoder, or a ResNet34's conv1 and
    layer1-3 (torchvision's state dict as .pth or .safetensors, or a MoCo checkpoint; the paper
    preset's encoder only)"""
    init_sha256: str | None = None
    """the sha256 of the init_from file, which train records; given, a file with another is refused"""
    freeze_encoder_steps: int = 0
    """the first steps, in which the encoder's weights and BatchNorm statistics stay as they
    started (then it trains at lr); 0: none; in [0, 2147483647]"""
    model: dict = field(default_factory=dict)
    """overrides of the preset's model config, by section (encoder, codebook, ...)"""

    def __post_init__(self):  # lr and seed first: their messages say why their bounds are where they are
        if self.init_sha256 is not None and not re.fullmatch(r"[0-9a-f]{64}", self.init_sha256):
            raise ConfigError("init_sha256", f"must be 64 lowercase hex digits, got {self.init_sha256!r}")
        if not 0 < self.lr <= FLOAT32_MAX:  # the weights are float32: a larger lr overflowed in Adam's step
            raise ConfigError("lr", f"must be a positive finite number (at most float32's {FLOAT32_MAX:.3g}), "
                                    f"got {self.lr}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError("seed", f"must be in 0..{MAX_SEED}, got {self.seed}")
        if self.device not in DEVICES:
            raise ConfigError("device", f"must be auto, cpu or cuda, got {self.device!r}")
        if self.sampling not in SAMPLINGS:
            raise ConfigError("sampling", f"must be {' or '.join(SAMPLINGS)}, got {self.sampling!r}")
        check_ranges(self)  # every other number: the range its docstring states
        model_config(self)  # the model overrides too: refused now, not after the data is loaded


def model_config(cfg: TrainConfig) -> ModelConfig:
    """The preset's model config with the run's overrides, section by section."""
    base = preset_model(cfg.preset).to_dict()
    for section, values in cfg.model.items():
        base.setdefault(section, {}).update(values)
    return ModelConfig.from_dict(base)


@dataclass(frozen=True)
class RunSettings:
    """The settings a run was trained with, as its checkpoint records them (checkpoint.py's
    ``run_settings`` reads them): what a resume goes on with."""

    train: dict
    """its TrainConfig fields (those TrainConfig still has)"""
    model: ModelConfig
    """the model it trains"""

    @classmethod
    def recorded(cls, train_config: dict, model_config: dict, where: str) -> "RunSettings":
        """The settings of a checkpoint's ``train_config`` and ``model_config``; ValueError
        naming ``where`` for a model config that does not fit."""
        fields = {f.name for f in dataclasses.fields(TrainConfig)}
        return cls({k: v for k, v in train_config.items() if k in fields},
                   ModelConfig.from_dict(model_config, f"{where}: model_config"))


def resolve_config(cli: dict, config_file: str | None, resumed: RunSettings | None = None) -> TrainConfig:
    """Preset defaults, then the JSON file ``config_file``, then command-line values (not None);
    the model overrides merge section by section. With ``resumed``, the settings the resumed
    run was trained with come between the preset's defaults and the file (over them when a
    preset is given anew), so a resumed run goes on as it was unless told otherwise; its model
    is the run's (the model overrides given are ignored), and the config says so: its ``model``
    holds what the run's model config sets apart from the preset's."""
    file_values = read_config_file(config_file) if config_file else {}
    given = {k: v for k, v in cli.items() if v is not None}
    recorded, running = ({}, None) if resumed is None else (resumed.train, resumed.model)
    explicit = given.get("preset") or file_values.get("preset")
    preset = explicit or recorded.get("preset") or TrainConfig.preset
    check_preset(preset)
    defaults = PRESETS[preset]["train"]
    base = {**recorded, **defaults} if explicit else {**defaults, **recorded}
    given_model = given.pop("model", {})
    if running is not None:
        model = file_model = overrides_of(running, preset)
    else:
        model = _merge_sections(file_values.get("model", {}), given_model, config_file)
        file_model = file_values.get("model", {})
    if config_file:  # the file on its own first: a value the command line overrides is checked too, and named
        _check_file_values({**base, **file_values, "model": file_model, "preset": preset}, config_file)
    values = {**base, **file_values, **given, "model": model, "preset": preset}
    return from_dict(TrainConfig, values, config_file or "config")


def overrides_of(model: ModelConfig, preset: str) -> dict:
    """The model overrides (TrainConfig.model) that make ``preset``'s model config ``model``:
    by section, the fields whose values differ."""
    base = preset_model(preset).to_dict()
    return {section: changed for section, values in model.to_dict().items()
            if (changed := {k: v for k, v in values.items() if base[section].get(k) != v})}


def _check_file_values(values: dict, path: str) -> None:
    """ValueError naming the file ``path`` and the key for a value of it out of its range
    (a ConfigError's field would be taken for the option of that name, which was not given)."""
    try:
        from_dict(TrainConfig, values, path)
    except ConfigError as e:
        raise ValueError(f"{path}: {e.field}{'' if e.message[:1] in ':,' else ' '}{e.message}") from None
    except ValueError as e:  # a model section's ("model config: codebook.lam ..."): the file named too
        raise ValueError(str(e) if str(e).startswith(f"{path}:") else f"{path}: {e}") from None


def read_config_file(path: str) -> dict:
    """The JSON object of TrainConfig fields in the file at ``path``."""
    try:
        values = read_json(Path(path))
    except OSError as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: must hold a JSON object of TrainConfig fields")
    return values


def _merge_sections(base: dict, over: dict, where) -> dict:
    if not isinstance(base, dict) or not all(isinstance(v, dict) for v in base.values()):
        raise ValueError(f"{where or 'config'}: 'model' must map sections (encoder, codebook, ...) to objects")
    out = {k: dict(v) for k, v in base.items()}
    for section, values in over.items():
        out.setdefault(section, {}).update(values)
    return out

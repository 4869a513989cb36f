"""The model's configuration, one dataclass per part, and the presets (as data)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from nrc_model.codebook import CodebookConfig
from nrc_model.decoder import DecoderConfig
from nrc_model.encoder import EncoderConfig
from nrc_model.render import RenderConfig
from nrc_model.variation import VariationConfig


@dataclass
class ModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    codebook: CodebookConfig = field(default_factory=CodebookConfig)
    variation: VariationConfig = field(default_factory=VariationConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        parts = {"encoder": EncoderConfig, "codebook": CodebookConfig, "variation": VariationConfig,
                 "decoder": DecoderConfig, "render": RenderConfig}
        unknown = set(d) - set(parts)
        if unknown:
            raise ValueError(f"model config: unknown sections {sorted(unknown)}")
        kwargs = {}
        for name, part in parts.items():
            values = dict(d.get(name, {}))
            known = {f.name for f in dataclasses.fields(part)}
            bad = set(values) - known
            if bad:
                raise ValueError(f"model config: unknown {name} fields {sorted(bad)}")
            if "blocks" in values and isinstance(values["blocks"], list):
                values["blocks"] = tuple(values["blocks"])
            kwargs[name] = part(**values)
        return cls(**kwargs)


# Presets: "paper" is the paper's configuration (a GPU job); "tiny" trains on 2 CPU cores in
# minutes with a loss that visibly falls; "small", the CPU recipe of benchmarks/quality.py, is
# tiny's model seeing 8 source views a step (at 64 rays each, the same rays a step): of the
# choices tried on 2 cores (encoder width, learning rate, samples, resolution, batch, eps; see
# BENCHMARKS.md) the only one that scored better on categories, and that within the noise.
TINY_MODEL = {
    "encoder": {"width": 8, "blocks": (1, 1, 1)},
    "codebook": {"max_codes": 32},
    "variation": {"hidden": 32},
    "decoder": {"hidden": 64, "blocks": 2, "frequencies": 4},
    "render": {"coarse": 16, "fine": 0},
}
PRESETS: dict[str, dict] = {
    "paper": {
        "model": {},
        "train": {"batch_size": 4, "rays": 128, "lr": 1e-4, "steps": 300000},
    },
    "tiny": {
        "model": TINY_MODEL,
        "train": {"batch_size": 4, "rays": 128, "lr": 1e-3, "steps": 300},
    },
    "small": {
        "model": {**TINY_MODEL, "codebook": {"max_codes": 64}},
        "train": {"batch_size": 8, "rays": 64, "lr": 1e-3, "steps": 20000},
    },
}


def preset_model(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return ModelConfig.from_dict(PRESETS[name]["model"])

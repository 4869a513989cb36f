"""Frozen per-frame features for downstream use (object navigation): each feature cell's
categorical code and the instance codes pooled to a small grid, in a Parquet file."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from nrc_data.run.errors import ConfigError
from nrc_data.run.fileio import atomic_path, sha256_file, write_json_atomic
from nrc_model.eval.codes import images_tensor, load_model
from nrc_model.eval.configs import FeaturesConfig
from nrc_model.eval.frames import read_frames, select_frames


@torch.no_grad()
def export_features(cfg: FeaturesConfig, progress: Callable[[int, int], None] | None = None) -> dict:
    """Per frame: the categorical code of every feature cell and the instance codes average-
    pooled to a ``grid`` x ``grid`` map, in OUT/features.parquet; OUT/meta.json says what."""
    grid, device, frames_root = cfg.grid, cfg.device, Path(cfg.frames)
    model = load_model(cfg.checkpoint, device)
    rows = select_frames(frames_root, cfg.split_from, cfg.split, cfg.max_frames)
    schema = pa.schema([("key", pa.string()), ("scene", pa.int32()), ("video", pa.int16()), ("t", pa.int32()),
                        ("codes", pa.list_(pa.uint16())), ("instance", pa.list_(pa.float16()))])
    out = Path(cfg.out)
    shape = None
    with atomic_path(out / "features.parquet") as tmp:
        with pq.ParquetWriter(tmp, schema) as writer:
            for start in range(0, len(rows), 16):
                chunk = rows[start:start + 16]
                frames = read_frames(frames_root, chunk)
                f = model.encode(images_tensor(frames, device))  # (B, D, h, w)
                B, D, h, w = f.shape
                if grid > min(h, w):  # pooling up to a larger grid only repeats cells (and can take TBs)
                    height, width = frames[0].rgb.shape[:2]
                    raise ConfigError("grid", f"{grid} is larger than the feature map ({w} x {h} cells for {width} x "
                                     f"{height} px frames); at most {min(h, w)}")
                cells = f.permute(0, 2, 3, 1).reshape(B, h * w, D)
                codes = model.codebook.nearest(cells)  # (B, h*w)
                instance = model.variation(model.codebook.codes[codes], cells)  # (B, h*w, D)
                pooled = torch.nn.functional.adaptive_avg_pool2d(instance.reshape(B, h, w, D).permute(0, 3, 1, 2), grid)
                pooled = pooled.permute(0, 2, 3, 1).reshape(B, -1).cpu().numpy().astype(np.float16)
                shape = {"codes": [h, w], "instance": [grid, grid, D]}
                writer.write_table(pa.table({
                    "key": [r["key"] for r in chunk], "scene": [r["scene"] for r in chunk],
                    "video": [r["video"] for r in chunk], "t": [r["t"] for r in chunk],
                    "codes": [c.tolist() for c in codes.cpu().numpy().astype(np.uint16)],
                    "instance": [p for p in pooled],
                }, schema=schema))
                if progress:
                    progress(min(start + 16, len(rows)), len(rows))
    meta = {"kind": "features", "checkpoint": str(cfg.checkpoint), "checkpoint_sha256": sha256_file(Path(cfg.checkpoint)),
            "frames": len(rows), "shapes": shape,
            "columns": {"codes": "categorical code per feature cell (H/2 x W/2, row-major), uint16",
                        "instance": "instance codes l + eps G([l, f]) average-pooled to grid x grid x D, row-major, float16"}}
    write_json_atomic(out / "meta.json", meta)
    return meta

"""The frames an evaluation reads: which (a split's scenes, evenly spaced), and their fields
decoded, a damaged field named by its shard and frame key."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from nrc_data.contract.fields import RGB
from nrc_data.contract.manifest import MANIFEST, load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame
from nrc_data.run.errors import ConfigError, DatasetError
from nrc_data.run.fileio import sha256_file
from nrc_data.sources.formats import nyu


def select_frames(frames: Path, split_from: Path | None = None, split: str = "test",
                  max_frames: int | None = None) -> list[dict]:
    """Index rows of the frames to evaluate: those of ``split``'s scenes when ``split_from``
    names a pair dataset made from ``frames``, or ``split``'s images when it names NYU's
    splits.mat and ``frames`` is an nyu import; at most ``max_frames``, evenly spaced."""
    frames = Path(frames)
    if max_frames is not None and max_frames < 1:
        raise ConfigError("max_frames", f"must be at least 1, got {max_frames}")
    manifest = load_manifest(frames, kind="frames")
    rows = load_index(frames, manifest).to_pylist()
    if split_from is not None:
        take = nyu_split_rows if Path(split_from).is_file() else pair_split_rows
        rows = take(frames, manifest, rows, Path(split_from), split)
    if not rows:
        raise DatasetError(f"{frames}: no frames to evaluate" + (f" in split {split!r}" if split_from else ""))
    if max_frames is not None and len(rows) > max_frames:
        rows = [rows[i] for i in np.linspace(0, len(rows) - 1, max_frames).round().astype(int)]
    return rows


def pair_split_rows(frames: Path, manifest: dict, rows: list[dict], split_from: Path, split: str) -> list[dict]:
    """The rows of the scenes of ``split`` of the pair dataset ``split_from``, made from ``frames``."""
    pairs = load_manifest(split_from, kind="pairs")
    if pairs["source"]["manifest_sha256"] != sha256_file(frames / MANIFEST):
        raise DatasetError(f"{split_from}: its pairs were made from another frame dataset than {frames}")
    if split not in pairs["splits"]:
        raise DatasetError(f"{split_from}: no split {split!r} (splits: {', '.join(pairs['splits'])})")
    scenes = set(pairs["splits"][split])
    return [r for r in rows if r["scene"] in scenes]


def nyu_split_rows(frames: Path, manifest: dict, rows: list[dict], split_from: Path, split: str) -> list[dict]:
    """The rows of the images of ``split`` (test: testNdxs) of NYU's splits.mat ``split_from``,
    by each frame's image number in its source (``frames`` an nyu import)."""
    backend = (manifest.get("generator") or {}).get("backend")
    if backend != "nyu":
        raise DatasetError(f"{split_from}: a file selects the images of an nrc-data ingest --format nyu import; "
                           f"{frames} is of {backend!r} (a pair dataset's directory selects scenes)")
    if split not in nyu.SPLITS:
        raise DatasetError(f"{split_from}: no split {split!r} (splits.mat holds {' and '.join(nyu.SPLITS)})")
    numbers = set(nyu.split_numbers(split_from, split))
    with FrameReader(frames) as reader:
        return [r for r in rows if nyu.image_number(reader.record(r).get("source")) in numbers]


def mask_only(root: Path, rows: list[dict]) -> bool:
    """Are the frames mask-only: some have an instance map, and each that has one names at most
    one instance (a foreground mask: an IDR/DTU import's)? From their records."""
    labelled = [r for r in rows if r.get("inst_offset") is not None]
    with FrameReader(Path(root)) as reader:
        return bool(labelled) and all(len(reader.record(r)["instances"]) <= 1 for r in labelled)


def read_frames(root: Path, rows: list[dict], need: tuple[str, ...] = ()) -> list[Frame]:
    """The frames of index rows, every field they have decoded (depth as float32 metres);
    ``need``: fields ("depth", "inst") the caller cannot do without (DatasetError if a frame
    lacks one)."""
    out = []
    with FrameReader(Path(root)) as reader:
        for row in rows:
            for field in need:
                if row[f"{field}_offset"] is None:
                    what = {"depth": "depth maps", "inst": "instance maps"}[field]
                    raise DatasetError(f"{root}: frame {row['key']} has no {field} field; this command needs {what}")
            out.append(reader.frame(row, float_dtype=np.float32))
    return out


def read_images(root: Path, rows: list[dict]) -> Iterator[np.ndarray]:
    """(H, W, 3) uint8 colour image of each row, in order (the other fields left unread)."""
    with FrameReader(Path(root)) as reader:
        for row in rows:
            yield reader.frame(row, fields=(RGB.name,)).rgb

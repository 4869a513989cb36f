"""Shared fixtures: tiny datasets the tests make themselves (no downloads)."""

from __future__ import annotations

from pathlib import Path

import pytest

from nrc_data.collect import CollectConfig, collect

TINY = dict(scenes=3, videos_per_scene=2, actions=12, seed=7, resolution=48)


def tiny_config(**overrides) -> CollectConfig:
    return CollectConfig(**{**TINY, **overrides})


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A 3-scene, 72-frame frame dataset at 48 px (read-only: copy it before changing it)."""
    root = tmp_path_factory.mktemp("frames") / "data"
    collect(root, tiny_config())
    return root


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes), to compare datasets byte for byte."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

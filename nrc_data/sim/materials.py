"""Procedural surface materials: a base colour, a second colour and a cheap pattern mixing them.

Patterns are evaluated in the renderer on the two in-plane coordinates of the face a ray hits,
so textures are free of storage and exactly repeatable.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

PLAIN, STRIPES, CHECKER, PLANKS, SPECKLE = range(5)


@dataclass(frozen=True)
class Material:
    base: tuple[float, float, float]  # RGB in [0, 1]
    alt: tuple[float, float, float]
    pattern: int
    scale: float  # metres per pattern cell


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0)))


def _shade(rgb, factor: float) -> tuple[float, float, float]:
    return tuple(float(min(max(c * factor, 0.0), 1.0)) for c in rgb)


def make_material(rng: np.random.Generator, kind: str) -> Material:
    """A random material of a kind: wood, fabric, painted, metal, ceramic, dark, plant, glow,
    tiles, carpet, plaster."""
    u = rng.random
    if kind == "wood":
        base = _hsv(0.06 + 0.04 * u(), 0.45 + 0.35 * u(), 0.25 + 0.55 * u())
        return Material(base, _shade(base, 0.75 + 0.1 * u()), int(rng.choice([PLANKS, STRIPES])), 0.08 + 0.12 * u())
    if kind == "fabric":
        base = _hsv(u(), 0.15 + 0.6 * u(), 0.3 + 0.6 * u())
        return Material(base, _shade(base, 0.8), SPECKLE, 0.02 + 0.02 * u())
    if kind == "painted":
        base = _hsv(u(), 0.05 + 0.5 * u(), 0.35 + 0.6 * u())
        return Material(base, base, PLAIN, 1.0)
    if kind == "metal":
        v = float(rng.choice([0.15, 0.6, 0.85])) + 0.1 * u()
        base = _hsv(0.6, 0.05 * u(), v)
        return Material(base, base, PLAIN, 1.0)
    if kind == "ceramic":
        base = _hsv(0.1 * u(), 0.05 * u(), 0.85 + 0.15 * u())
        return Material(base, base, PLAIN, 1.0)
    if kind == "dark":
        base = _hsv(0.6, 0.2 * u(), 0.05 + 0.08 * u())
        return Material(base, base, PLAIN, 1.0)
    if kind == "plant":
        base = _hsv(0.25 + 0.1 * u(), 0.5 + 0.4 * u(), 0.25 + 0.4 * u())
        return Material(base, _shade(base, 0.6), SPECKLE, 0.05)
    if kind == "glow":
        base = _hsv(0.12, 0.15 + 0.2 * u(), 0.9 + 0.1 * u())
        return Material(base, base, PLAIN, 1.0)
    if kind == "tiles":
        base = _hsv(u(), 0.05 + 0.3 * u(), 0.5 + 0.45 * u())
        return Material(base, _shade(base, 0.7 + 0.2 * u()), CHECKER, 0.2 + 0.3 * u())
    if kind == "carpet":
        base = _hsv(u(), 0.1 + 0.5 * u(), 0.25 + 0.5 * u())
        return Material(base, _shade(base, 0.85), SPECKLE, 0.015 + 0.02 * u())
    if kind == "plaster":
        base = _hsv(u(), 0.03 + 0.3 * u(), 0.55 + 0.4 * u())
        alt = _shade(base, 0.88 + 0.06 * u())
        return Material(base, alt, int(rng.choice([PLAIN, PLAIN, STRIPES, SPECKLE])), 0.1 + 0.4 * u())
    raise ValueError(f"unknown material kind {kind!r}")


def material_arrays(materials: list[Material]) -> dict[str, np.ndarray]:
    """The material table as arrays: base (M, 3), alt (M, 3), pattern (M,), scale (M,)."""
    return {
        "base": np.array([m.base for m in materials], np.float32).reshape(-1, 3),
        "alt": np.array([m.alt for m in materials], np.float32).reshape(-1, 3),
        "pattern": np.array([m.pattern for m in materials], np.int64),
        "scale": np.array([m.scale for m in materials], np.float32),
    }

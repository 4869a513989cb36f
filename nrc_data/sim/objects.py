"""Furniture categories, each a recognisable shape built from several boxes.

A model lives in its own frame: footprint centred on the origin, width along x, depth along z,
the back at z = +depth/2 (it goes against a wall), the front at -depth/2, standing on y = 0.
Every instance draws its own sizes and materials, so no single colour marks a category.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Class ids 1..3 are the room's surfaces; furniture follows. Names mirror THOR's categories.
STRUCTURE_CLASSES = ("Wall", "Floor", "Ceiling")
FURNITURE_CLASSES = (
    "Bed", "Sofa", "ArmChair", "Chair", "DiningTable", "CoffeeTable", "SideTable", "Desk",
    "Dresser", "Cabinet", "Fridge", "Television", "TVStand", "Toilet", "Bathtub", "CounterTop",
    "ShelvingUnit", "FloorLamp", "HousePlant",
)
CLASS_NAMES = STRUCTURE_CLASSES + FURNITURE_CLASSES
CLASS_IDS = {name: i + 1 for i, name in enumerate(CLASS_NAMES)}


@dataclass
class ObjectModel:
    """A category instance in its local frame: boxes (lo, hi) with a material role each."""

    category: str
    roles: list[str]  # material kind per role
    parts: list[tuple[tuple[float, float, float], tuple[float, float, float], int]] = field(default_factory=list)

    def box(self, x0, x1, y0, y1, z0, z1, role=0) -> None:
        self.parts.append(((x0, y0, z0), (x1, y1, z1), role))

    @property
    def size(self) -> tuple[float, float, float]:
        """(width, height, depth) of the bounds."""
        lo = np.min([p[0] for p in self.parts], axis=0)
        hi = np.max([p[1] for p in self.parts], axis=0)
        return float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2] - lo[2])


def _legs(m: ObjectModel, w, d, h, t, inset, role) -> None:
    for sx in (-1, 1):
        for sz in (-1, 1):
            x = sx * (w / 2 - inset - t / 2)
            z = sz * (d / 2 - inset - t / 2)
            m.box(x - t / 2, x + t / 2, 0, h, z - t / 2, z + t / 2, role)


def bed(r):
    m = ObjectModel("Bed", ["wood", "fabric", "ceramic", "fabric"])
    w, d, h = r.uniform(1.0, 1.9), r.uniform(1.9, 2.2), r.uniform(0.25, 0.4)
    hb = r.uniform(0.85, 1.25)
    m.box(-w / 2, w / 2, 0, h, -d / 2, d / 2 - 0.08, 0)
    m.box(-w / 2 + 0.03, w / 2 - 0.03, h, h + 0.2, -d / 2 + 0.03, d / 2 - 0.1, 1)
    m.box(-w / 2, w / 2, 0, hb, d / 2 - 0.08, d / 2, 0)
    m.box(-w / 2 + 0.01, w / 2 - 0.01, h + 0.12, h + 0.24, -d / 2 + 0.01, d / 2 * 0.25, 3)  # blanket
    n = 2 if w > 1.3 else 1
    pw = (w - 0.2) / n
    for i in range(n):
        x0 = -w / 2 + 0.1 + i * pw
        m.box(x0 + 0.03, x0 + pw - 0.03, h + 0.2, h + 0.33, d / 2 - 0.45, d / 2 - 0.12, 2)
    return m


def _upholstered(m: ObjectModel, w, d, cushions, r) -> ObjectModel:
    seat, arm_w, arm_h = r.uniform(0.38, 0.45), r.uniform(0.12, 0.22), r.uniform(0.55, 0.7)
    back_h, back_d = r.uniform(0.75, 0.95), r.uniform(0.15, 0.25)
    m.box(-w / 2 + arm_w, w / 2 - arm_w, 0.1, seat, -d / 2, d / 2 - back_d, 0)
    m.box(-w / 2, w / 2, 0.1, back_h, d / 2 - back_d, d / 2, 0)
    for sx in (-1, 1):
        x_in, x_out = sx * (w / 2 - arm_w), sx * w / 2
        m.box(min(x_in, x_out), max(x_in, x_out), 0.1, arm_h, -d / 2, d / 2 - back_d, 0)
    cw = (w - 2 * arm_w) / cushions
    for i in range(cushions):
        x0 = -w / 2 + arm_w + i * cw
        m.box(x0 + 0.01, x0 + cw - 0.01, seat, seat + 0.1, -d / 2 + 0.02, d / 2 - back_d, 1)
    _legs(m, w, d, 0.1, 0.05, 0.04, 2)
    return m


def sofa(r):
    m = ObjectModel("Sofa", ["fabric", "fabric", "wood"])
    return _upholstered(m, r.uniform(1.6, 2.4), r.uniform(0.8, 1.0), int(r.integers(2, 4)), r)


def armchair(r):
    m = ObjectModel("ArmChair", ["fabric", "fabric", "wood"])
    return _upholstered(m, r.uniform(0.75, 1.0), r.uniform(0.75, 0.9), 1, r)


def chair(r):
    m = ObjectModel("Chair", ["wood", "fabric"])
    w, d, seat = r.uniform(0.42, 0.5), r.uniform(0.44, 0.52), r.uniform(0.43, 0.47)
    top = r.uniform(0.85, 1.0)
    _legs(m, w, d, seat - 0.05, 0.04, 0.0, 0)
    m.box(-w / 2, w / 2, seat - 0.05, seat, -d / 2, d / 2, 1)
    for sx in (-1, 1):
        x = sx * (w / 2 - 0.02)
        m.box(x - 0.02, x + 0.02, seat, top, d / 2 - 0.04, d / 2, 0)
    m.box(-w / 2, w / 2, top - 0.25, top, d / 2 - 0.035, d / 2 - 0.005, 0)
    return m


def _table(m: ObjectModel, w, d, h, r, shelf: bool) -> ObjectModel:
    top_t = r.uniform(0.03, 0.05)
    m.box(-w / 2, w / 2, h - top_t, h, -d / 2, d / 2, 0)
    _legs(m, w, d, h - top_t, r.uniform(0.04, 0.08), r.uniform(0.02, 0.08), 1)
    if shelf:
        m.box(-w / 2 + 0.08, w / 2 - 0.08, 0.1, 0.13, -d / 2 + 0.08, d / 2 - 0.08, 0)
    return m


def dining_table(r):
    m = ObjectModel("DiningTable", ["wood", "wood"])
    return _table(m, r.uniform(1.2, 1.9), r.uniform(0.8, 1.0), r.uniform(0.73, 0.78), r, shelf=False)


def coffee_table(r):
    m = ObjectModel("CoffeeTable", ["wood", "metal"])
    return _table(m, r.uniform(0.9, 1.3), r.uniform(0.5, 0.7), r.uniform(0.38, 0.48), r, shelf=bool(r.random() < 0.6))


def side_table(r):
    m = ObjectModel("SideTable", ["wood", "wood", "metal"])
    w, d, h = r.uniform(0.4, 0.55), r.uniform(0.38, 0.5), r.uniform(0.5, 0.65)
    _table(m, w, d, h, r, shelf=False)
    m.box(-w / 2 + 0.05, w / 2 - 0.05, h - 0.2, h - 0.04, -d / 2 + 0.04, d / 2 - 0.04, 1)  # drawer box
    m.box(-0.06, 0.06, h - 0.13, h - 0.1, -d / 2 + 0.02, -d / 2 + 0.04, 2)  # knob
    return m


def desk(r):
    m = ObjectModel("Desk", ["wood", "painted", "metal"])
    w, d, h = r.uniform(1.0, 1.6), r.uniform(0.55, 0.75), r.uniform(0.72, 0.77)
    m.box(-w / 2, w / 2, h - 0.03, h, -d / 2, d / 2, 0)
    m.box(-w / 2, -w / 2 + 0.03, 0, h - 0.03, -d / 2, d / 2, 0)
    m.box(w / 2 - 0.42, w / 2, 0, h - 0.03, -d / 2 + 0.02, d / 2, 0)  # drawer unit
    m.box(-w / 2 + 0.03, w / 2 - 0.42, h - 0.33, h - 0.03, d / 2 - 0.02, d / 2, 0)  # modesty panel
    for i in range(3):
        y0 = 0.05 + i * (h - 0.1) / 3
        m.box(w / 2 - 0.4, w / 2 - 0.02, y0, y0 + (h - 0.1) / 3 - 0.03, -d / 2, -d / 2 + 0.02, 1)
        m.box(w / 2 - 0.26, w / 2 - 0.16, y0 + 0.1, y0 + 0.12, -d / 2 - 0.02, -d / 2, 2)
    return m


def dresser(r):
    m = ObjectModel("Dresser", ["wood", "painted", "metal"])
    w, d, h = r.uniform(0.9, 1.5), r.uniform(0.45, 0.55), r.uniform(0.8, 1.1)
    m.box(-w / 2 + 0.03, w / 2 - 0.03, 0, 0.06, -d / 2 + 0.05, d / 2 - 0.03, 0)  # plinth
    m.box(-w / 2, w / 2, 0.06, h - 0.03, -d / 2 + 0.02, d / 2, 0)
    m.box(-w / 2 - 0.01, w / 2 + 0.01, h - 0.03, h, -d / 2, d / 2, 0)
    rows, cols = int(r.integers(3, 5)), 2 if w > 1.1 else 1
    fh, fw = (h - 0.13) / rows, (w - 0.04) / cols
    for i in range(rows):
        for j in range(cols):
            x0, y0 = -w / 2 + 0.02 + j * fw, 0.08 + i * fh
            m.box(x0 + 0.01, x0 + fw - 0.01, y0 + 0.01, y0 + fh - 0.01, -d / 2, -d / 2 + 0.02, 1)
            xc = x0 + fw / 2
            m.box(xc - 0.06, xc + 0.06, y0 + fh / 2 - 0.01, y0 + fh / 2 + 0.01, -d / 2 - 0.02, -d / 2, 2)
    return m


def cabinet(r):
    m = ObjectModel("Cabinet", ["wood", "painted", "metal"])
    w, d, h = r.uniform(0.6, 1.0), r.uniform(0.4, 0.55), r.uniform(1.5, 2.0)
    m.box(-w / 2, w / 2, 0, h, -d / 2 + 0.02, d / 2, 0)
    for sx in (-1, 1):
        x0, x1 = sorted((0.005 * sx, sx * (w / 2 - 0.01)))
        m.box(x0, x1, 0.08, h - 0.04, -d / 2, -d / 2 + 0.02, 1)
        xh = sx * 0.05
        m.box(xh - 0.01, xh + 0.01, h / 2 - 0.12, h / 2 + 0.12, -d / 2 - 0.025, -d / 2, 2)
    return m


def fridge(r):
    m = ObjectModel("Fridge", ["metal", "metal", "dark"])
    w, d, h = r.uniform(0.7, 0.9), r.uniform(0.65, 0.75), r.uniform(1.7, 1.95)
    split = h * r.uniform(0.6, 0.7)
    m.box(-w / 2, w / 2, 0, h, -d / 2 + 0.05, d / 2, 0)
    m.box(-w / 2, w / 2, 0.02, split - 0.01, -d / 2, -d / 2 + 0.05, 1)
    m.box(-w / 2, w / 2, split + 0.01, h - 0.01, -d / 2, -d / 2 + 0.05, 1)
    x = w / 2 - 0.08
    m.box(x - 0.015, x + 0.015, split - 0.55, split - 0.1, -d / 2 - 0.04, -d / 2, 2)
    m.box(x - 0.015, x + 0.015, split + 0.08, split + 0.35, -d / 2 - 0.04, -d / 2, 2)
    return m


def television(r):
    m = ObjectModel("Television", ["dark", "dark", "metal"])
    w, h = r.uniform(0.8, 1.4), r.uniform(0.5, 0.8)
    foot_h = 0.08
    m.box(-0.15, 0.15, 0, 0.02, -0.1, 0.1, 2)  # foot
    m.box(-0.03, 0.03, 0.02, foot_h, -0.01, 0.03, 2)  # neck
    m.box(-w / 2, w / 2, foot_h, foot_h + h, -0.03, 0.04, 0)  # bezel
    m.box(-w / 2 + 0.02, w / 2 - 0.02, foot_h + 0.02, foot_h + h - 0.02, -0.035, -0.03, 1)  # screen
    return m


def tv_stand(r):
    m = ObjectModel("TVStand", ["wood", "dark"])
    w, d, h = r.uniform(1.2, 1.8), r.uniform(0.4, 0.5), r.uniform(0.45, 0.6)
    t = 0.03
    m.box(-w / 2, w / 2, h - t, h, -d / 2, d / 2, 0)
    m.box(-w / 2, w / 2, 0.04, 0.04 + t, -d / 2, d / 2, 0)
    for x in (-w / 2, w / 2 - t, -t / 2):
        m.box(x, x + t, 0, h - t, -d / 2, d / 2, 0)
    m.box(-w / 2 + t, w / 2 - t, 0.04 + t, h - t, d / 2 - 0.01, d / 2, 1)  # back panel
    return m


def toilet(r):
    m = ObjectModel("Toilet", ["ceramic", "ceramic"])
    w, d = r.uniform(0.36, 0.42), r.uniform(0.62, 0.72)
    m.box(-w / 2, w / 2, 0.4, r.uniform(0.75, 0.85), d / 2 - 0.2, d / 2, 0)  # tank
    m.box(-w / 2 + 0.05, w / 2 - 0.05, 0, 0.38, -d / 2 + 0.05, d / 2 - 0.05, 0)  # bowl base
    m.box(-w / 2, w / 2, 0.38, 0.43, -d / 2, d / 2 - 0.2, 1)  # seat
    return m


def bathtub(r):
    m = ObjectModel("Bathtub", ["ceramic", "ceramic"])
    w, d, h, t = r.uniform(1.5, 1.8), r.uniform(0.7, 0.8), r.uniform(0.5, 0.6), 0.08
    m.box(-w / 2, w / 2, 0, 0.12, -d / 2, d / 2, 1)
    m.box(-w / 2, w / 2, 0.12, h, -d / 2, -d / 2 + t, 0)
    m.box(-w / 2, w / 2, 0.12, h, d / 2 - t, d / 2, 0)
    m.box(-w / 2, -w / 2 + t, 0.12, h, -d / 2 + t, d / 2 - t, 0)
    m.box(w / 2 - t, w / 2, 0.12, h, -d / 2 + t, d / 2 - t, 0)
    return m


def counter_top(r):
    m = ObjectModel("CounterTop", ["painted", "tiles", "metal"])
    w, d, h = r.uniform(1.0, 2.4), r.uniform(0.6, 0.65), r.uniform(0.88, 0.92)
    m.box(-w / 2 + 0.02, w / 2 - 0.02, 0, 0.1, -d / 2 + 0.08, d / 2, 0)  # plinth
    m.box(-w / 2, w / 2, 0.1, h - 0.04, -d / 2 + 0.03, d / 2, 0)
    m.box(-w / 2, w / 2, h - 0.04, h, -d / 2, d / 2, 1)  # the counter slab
    n = max(1, int(w / 0.5))
    dw = w / n
    for i in range(n):
        xc = -w / 2 + (i + 0.5) * dw
        m.box(xc - 0.015, xc + 0.015, h - 0.2, h - 0.1, -d / 2 + 0.005, -d / 2 + 0.03, 2)
    return m


def shelving_unit(r):
    m = ObjectModel("ShelvingUnit", ["wood", "painted"])
    w, d, h, t = r.uniform(0.6, 1.2), r.uniform(0.3, 0.4), r.uniform(1.2, 2.0), 0.025
    m.box(-w / 2, -w / 2 + t, 0, h, -d / 2, d / 2, 0)
    m.box(w / 2 - t, w / 2, 0, h, -d / 2, d / 2, 0)
    m.box(-w / 2 + t, w / 2 - t, 0, h, d / 2 - 0.01, d / 2, 1)
    n = int(r.integers(3, 6))
    for i in range(n + 1):
        y = 0.05 + i * (h - 0.05 - t) / n
        m.box(-w / 2 + t, w / 2 - t, y, y + t, -d / 2, d / 2 - 0.01, 0)
    return m


def floor_lamp(r):
    m = ObjectModel("FloorLamp", ["metal", "glow"])
    h, s = r.uniform(1.4, 1.8), r.uniform(0.3, 0.45)
    m.box(-0.15, 0.15, 0, 0.03, -0.15, 0.15, 0)
    m.box(-0.015, 0.015, 0.03, h - 0.3, -0.015, 0.015, 0)
    m.box(-s / 2, s / 2, h - 0.3, h, -s / 2, s / 2, 1)
    return m


def house_plant(r):
    m = ObjectModel("HousePlant", ["ceramic", "plant"])
    p, ph, fh = r.uniform(0.25, 0.4), r.uniform(0.25, 0.45), r.uniform(0.4, 1.0)
    m.box(-p / 2, p / 2, 0, ph, -p / 2, p / 2, 0)
    f = p * 1.3
    m.box(-f / 2, f / 2, ph, ph + fh, -p / 5, p / 5, 1)
    m.box(-p / 5, p / 5, ph, ph + fh * 0.9, -f / 2, f / 2, 1)
    m.box(-p / 3, p / 3, ph + fh * 0.2, ph + fh * 0.75, -p / 3, p / 3, 1)
    return m


BUILDERS = {
    "Bed": bed, "Sofa": sofa, "ArmChair": armchair, "Chair": chair, "DiningTable": dining_table,
    "CoffeeTable": coffee_table, "SideTable": side_table, "Desk": desk, "Dresser": dresser,
    "Cabinet": cabinet, "Fridge": fridge, "Television": television, "TVStand": tv_stand,
    "Toilet": toilet, "Bathtub": bathtub, "CounterTop": counter_top, "ShelvingUnit": shelving_unit,
    "FloorLamp": floor_lamp, "HousePlant": house_plant,
}
assert set(BUILDERS) == set(FURNITURE_CLASSES)


def build(category: str, rng: np.random.Generator) -> ObjectModel:
    """A new instance of ``category`` with its own sizes."""
    return BUILDERS[category](rng)

"""Furniture placement: recipes per room kind, placed on a fine occupancy grid.

Every footprint claims the grid cells it touches, so two objects never share a cell and never
interpenetrate; doorways keep a clear zone so the agent can pass between rooms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .layout import CELL, FloorPlan
from .objects import ObjectModel, build

RES = 0.05  # metres per occupancy cell
GAP = 0.04  # clearance kept between footprints and walls
MAX_COVER = 0.45  # stop furnishing a room when footprints cover this fraction of it
LARGE_ROOM = 20.0  # m^2: larger rooms go through their optional items twice

# (placement, category, probability, children); children are placed relative to their parent.
RECIPES = {
    "bedroom": [
        ("wall", "Bed", 1.0, [("beside", "SideTable", 0.7), ("beside", "SideTable", 0.5)]),
        ("wall", "Dresser", 0.7, []),
        ("wall", "Desk", 0.5, [("front", "Chair", 0.9)]),
        ("wall", "ArmChair", 0.4, []),
        ("wall", "TVStand", 0.3, [("on", "Television", 1.0)]),
        ("wall", "ShelvingUnit", 0.4, []),
        ("wall", "Cabinet", 0.3, []),
        ("wall", "FloorLamp", 0.4, []),
        ("wall", "HousePlant", 0.5, []),
    ],
    "living": [
        ("wall", "Sofa", 1.0, [("front", "CoffeeTable", 0.8)]),
        ("wall", "TVStand", 0.8, [("on", "Television", 0.95)]),
        ("wall", "ArmChair", 0.6, []),
        ("wall", "ArmChair", 0.3, []),
        ("free", "DiningTable", 0.3, [("around", "Chair", 0.8)]),
        ("wall", "SideTable", 0.5, []),
        ("wall", "ShelvingUnit", 0.5, []),
        ("wall", "FloorLamp", 0.6, []),
        ("wall", "HousePlant", 0.6, []),
    ],
    "kitchen": [
        ("wall", "Fridge", 1.0, []),
        ("wall", "CounterTop", 1.0, []),
        ("wall", "CounterTop", 0.7, []),
        ("free", "DiningTable", 0.7, [("around", "Chair", 0.8)]),
        ("wall", "Cabinet", 0.5, []),
        ("wall", "ShelvingUnit", 0.3, []),
        ("wall", "HousePlant", 0.3, []),
    ],
    "bathroom": [
        ("wall", "Toilet", 1.0, []),
        ("wall", "Bathtub", 0.7, []),
        ("wall", "CounterTop", 0.8, []),
        ("wall", "Cabinet", 0.4, []),
        ("wall", "HousePlant", 0.2, []),
    ],
}

# Local back direction (+z) after a rotation by r quarter turns about +y, in world (x, z).
BACK_DIRS = ((0, 1), (1, 0), (0, -1), (-1, 0))


@dataclass
class Placed:
    """An object instance in the world: boxes (lo, hi) and material role per box."""

    model: ObjectModel
    rotation: int  # quarter turns
    center: tuple[float, float]  # footprint centre (x, z)
    base_y: float  # 0 on the floor, the supporter's top when stacked
    room: int

    def world_boxes(self) -> list[tuple[np.ndarray, np.ndarray, int]]:
        out = []
        for lo, hi, role in self.model.parts:
            corners = np.array([[x, z] for x in (lo[0], hi[0]) for z in (lo[2], hi[2])])
            rc = np.array([_rotate(p, self.rotation) for p in corners]) + self.center
            wlo = np.array([rc[:, 0].min(), lo[1] + self.base_y, rc[:, 1].min()])
            whi = np.array([rc[:, 0].max(), hi[1] + self.base_y, rc[:, 1].max()])
            out.append((wlo, whi, role))
        return out

    def footprint(self) -> tuple[float, float, float, float]:
        """(x0, z0, x1, z1) of the object's bounds on the floor."""
        boxes = self.world_boxes()
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        return float(lo[0]), float(lo[2]), float(hi[0]), float(hi[2])


def _rotate(p, r: int) -> tuple[float, float]:
    x, z = p
    return ((x, z), (z, -x), (-x, -z), (-z, x))[r % 4]


class OccupancyGrid:
    """Fine grid over the plan: the room of each cell, and which cells furniture may not use."""

    def __init__(self, plan: FloorPlan):
        f = int(round(CELL / RES))
        self.room = np.kron(plan.labels, np.ones((f, f), np.int32))
        self.blocked = self.room == 0
        for wall in plan.walls:
            self.claim((wall.lo[0], wall.lo[2], wall.hi[0], wall.hi[2]), margin=GAP)
        self.reserved = np.zeros_like(self.blocked)  # doorway zones: free to walk, not to furnish
        for door in plan.doors:
            c, s0, s1 = door.line * CELL, door.start * CELL, door.stop * CELL
            if door.axis == 0:
                self.mark(self.reserved, (c - 0.9, s0 - 0.2, c + 0.9, s1 + 0.2))
            else:
                self.mark(self.reserved, (s0 - 0.2, c - 0.9, s1 + 0.2, c + 0.9))

    def cells(self, rect, margin=0.0):
        x0, z0, x1, z1 = rect
        i0 = max(int(math.floor((x0 - margin) / RES)), 0)
        k0 = max(int(math.floor((z0 - margin) / RES)), 0)
        i1 = min(int(math.ceil((x1 + margin) / RES)), self.room.shape[0])
        k1 = min(int(math.ceil((z1 + margin) / RES)), self.room.shape[1])
        return slice(i0, i1), slice(k0, k1)

    def mark(self, grid, rect, margin=0.0) -> None:
        grid[self.cells(rect, margin)] = True

    def claim(self, rect, margin=0.0) -> None:
        self.mark(self.blocked, rect, margin)

    def fits(self, rect, room: int) -> bool:
        x0, z0, x1, z1 = rect
        if x0 < 0 or z0 < 0 or x1 > self.room.shape[0] * RES or z1 > self.room.shape[1] * RES:
            return False
        sl = self.cells(rect, margin=GAP)
        return bool((self.room[sl] == room).all() and not self.blocked[sl].any() and not self.reserved[sl].any())


def _try_wall(model, room, grid, rng) -> Placed | None:
    """Back against a wall: start at a random cell, slide backwards until blocked."""
    ys, xs = np.nonzero(grid.room.T == room.label)
    r = int(rng.integers(4))
    k = int(rng.integers(len(xs)))
    center = np.array([(xs[k] + 0.5) * RES, (ys[k] + 0.5) * RES])
    back = np.array(BACK_DIRS[r], float)
    p = Placed(model, r, tuple(center), 0.0, room.label)
    if not grid.fits(p.footprint(), room.label):
        return None
    for _ in range(400):
        nxt = Placed(model, r, tuple(np.array(p.center) + back * RES), 0.0, room.label)
        if not grid.fits(nxt.footprint(), room.label):
            break
        p = nxt
    return p


def _try_free(model, room, grid, rng) -> Placed | None:
    ys, xs = np.nonzero(grid.room.T == room.label)
    k = int(rng.integers(len(xs)))
    p = Placed(model, int(rng.integers(4)), ((xs[k] + 0.5) * RES, (ys[k] + 0.5) * RES), 0.0, room.label)
    return p if grid.fits(p.footprint(), room.label) else None


def _seats(kind: str, parent: Placed) -> int:
    """How many children of this kind a parent takes: chairs go two or four around a table."""
    return (4 if parent.model.size[0] > 1.3 else 2) if kind == "around" else 1


def _relative(kind: str, parent: Placed, model: ObjectModel, index: int) -> Placed:
    """Child ``index`` beside, in front of, around or on its parent."""
    pw, ph, pd = parent.model.size
    cw, ch, cd = model.size
    c = np.array(parent.center)
    back = np.array(BACK_DIRS[parent.rotation], float)
    right = np.array(_rotate((1.0, 0.0), parent.rotation))
    r = parent.rotation
    if kind == "beside":  # right then left of the parent, backs aligned
        side = 1 if index % 2 == 0 else -1
        pos = c + side * right * (pw / 2 + 0.08 + cw / 2) + back * (pd / 2 - cd / 2)
        return Placed(model, r, tuple(pos), 0.0, parent.room)
    if kind == "front":  # a chair faces its desk; a coffee table stands before the sofa
        facing = (r + 2) % 4 if model.category == "Chair" else r
        gap = -0.15 if model.category == "Chair" else 0.45
        pos = c - back * (pd / 2 + gap + cd / 2)
        return Placed(model, facing, tuple(pos), 0.0, parent.room)
    if kind == "around":  # chairs on the two long sides of a table, facing it
        side, rot = ((1, r), (-1, (r + 2) % 4))[index % 2]
        offset = (-0.25, 0.25)[index // 2] * pw if _seats(kind, parent) == 4 else 0.0
        pos = c + side * back * (pd / 2 - 0.1 + cd / 2) + right * offset
        return Placed(model, rot, tuple(pos), 0.0, parent.room)
    if kind == "on":  # on the parent's top, centred, near its back
        pos = c + back * (pd / 2 - cd / 2 - 0.05)
        return Placed(model, r, tuple(pos), ph, parent.room)
    raise ValueError(f"unknown relative placement {kind!r}")


def furnish(plan: FloorPlan, rng: np.random.Generator) -> tuple[list[Placed], OccupancyGrid]:
    """Place furniture in every room of ``plan``; return the objects and the occupancy grid."""
    grid = OccupancyGrid(plan)
    placed: list[Placed] = []
    for room in plan.rooms:
        area = float((grid.room == room.label).sum()) * RES * RES
        covered = 0.0
        recipe = RECIPES[room.kind]
        if area > LARGE_ROOM:
            recipe = recipe + [item for item in recipe if item[2] < 1.0]
        for how, category, prob, children in recipe:
            if rng.random() >= prob or covered > MAX_COVER * area:
                continue
            model = build(category, rng)
            try_place = _try_wall if how == "wall" else _try_free
            parent = None
            for _ in range(40):
                parent = try_place(model, room, grid, rng)
                if parent is not None:
                    break
            if parent is None:
                continue
            _accept(parent, grid, placed)
            covered += _area(parent)
            for j, (kind, child_category, child_prob) in enumerate(children):
                for seat in range(_seats(kind, parent)):
                    if rng.random() < child_prob:
                        child = _relative(kind, parent, build(child_category, rng), seat if kind == "around" else j)
                        if _supported_or_fits(kind, parent, child, grid):
                            _accept(child, grid, placed, claim=kind != "on")
    return placed, grid


def _supported_or_fits(kind: str, parent: Placed, child: Placed, grid: OccupancyGrid) -> bool:
    if kind == "on":  # must rest within the supporter's top
        pw, _, pd = parent.model.size
        cw, _, cd = child.model.size
        return cw <= pw - 0.06 and cd <= pd - 0.1
    return grid.fits(child.footprint(), parent.room)


def _accept(p: Placed, grid: OccupancyGrid, placed: list[Placed], claim: bool = True) -> None:
    if claim:
        grid.claim(p.footprint())
    placed.append(p)


def _area(p: Placed) -> float:
    x0, z0, x1, z1 = p.footprint()
    return (x1 - x0) * (z1 - z0)

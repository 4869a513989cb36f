"""Floor plans: one to three rooms on a 0.25 m grid, joined by doorways, and their walls.

A plan is a grid of room labels (0 = outside). Walls stand on every grid edge where the label
changes, except in doorways; each wall is a half-thick box on each side that has a room, so a
wall between two rooms shows each room its own paint. Floors and ceilings are thin boxes over
each room's rectangles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CELL = 0.25  # metres per plan cell
WALL_T = 0.1  # wall thickness (each room gets half)
DOOR_CELLS = 4  # a 1 m doorway
DOOR_TOP = 2.1  # lintel height
MIN_CELLS, MAX_CELLS = 12, 32  # rooms are 3 to 8 m across

ROOM_KINDS = ("living", "bedroom", "kitchen", "bathroom")


@dataclass
class Room:
    label: int
    kind: str
    rects: list[tuple[int, int, int, int]]  # (x0, z0, x1, z1) in cells, half-open


@dataclass
class Door:
    rooms: tuple[int, int]
    axis: int  # 0: the doorway lies on a line of constant x, 1: of constant z
    line: int  # that coordinate, in cells
    start: int  # extent along the other axis, in cells, half-open
    stop: int

    def rooms_by_side(self, labels: np.ndarray) -> tuple[int, int]:
        """The rooms before and after the doorway's line."""
        if self.axis == 0:
            return int(labels[self.line - 1, self.start]), int(labels[self.line, self.start])
        return int(labels[self.start, self.line - 1]), int(labels[self.start, self.line])


@dataclass
class WallBox:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    room: int  # the room whose side this is


@dataclass
class FloorPlan:
    labels: np.ndarray  # (NX, NZ) room label per cell, 0 = outside
    rooms: list[Room]
    doors: list[Door]
    height: float  # ceiling height, metres
    walls: list[WallBox] = field(default_factory=list)

    @property
    def extent(self) -> tuple[float, float]:
        return self.labels.shape[0] * CELL, self.labels.shape[1] * CELL


def _place_rooms(rng: np.random.Generator, n_rooms: int) -> tuple[np.ndarray, list[Room]]:
    canvas = np.zeros((4 * MAX_CELLS, 4 * MAX_CELLS), np.int32)
    rooms: list[Room] = []

    def size(kind):
        hi = 17 if kind == "bathroom" else MAX_CELLS + 1
        return int(rng.integers(MIN_CELLS, hi)), int(rng.integers(MIN_CELLS, hi))

    kinds = _room_kinds(rng, n_rooms)
    w, d = size(kinds[0])
    x0 = z0 = (canvas.shape[0] - MAX_CELLS) // 2
    first = Room(1, kinds[0], [(x0, z0, x0 + w, z0 + d)])
    canvas[x0:x0 + w, z0:z0 + d] = 1
    if n_rooms == 1 and rng.random() < 0.5:  # an L- or T-shaped room
        ew, ed = size(kinds[0])
        ex = x0 + int(rng.integers(-ew // 2, w - ew // 2))
        ez = z0 + d - int(rng.integers(2, 5))
        ez0, ex0 = max(ez, 0), max(ex, 0)
        first.rects.append((ex0, ez0, ex0 + ew, ez0 + ed))
        canvas[ex0:ex0 + ew, ez0:ez0 + ed] = 1
    rooms.append(first)
    for label in range(2, n_rooms + 1):
        kind = kinds[label - 1]
        for _ in range(50):
            parent = rooms[int(rng.integers(len(rooms)))]
            px0, pz0, px1, pz1 = parent.rects[0]
            w, d = size(kind)
            side = int(rng.integers(4))
            if side in (0, 1):  # east / west of the parent, sharing part of an x-edge
                z = int(rng.integers(pz0 - d + 8, pz1 - 8 + 1))
                x = px1 if side == 0 else px0 - w
                rect = (x, z, x + w, z + d)
            else:  # north / south
                x = int(rng.integers(px0 - w + 8, px1 - 8 + 1))
                z = pz1 if side == 2 else pz0 - d
                rect = (x, z, x + w, z + d)
            rx0, rz0, rx1, rz1 = rect
            if rx0 < 0 or rz0 < 0 or rx1 > canvas.shape[0] or rz1 > canvas.shape[1]:
                continue
            if canvas[rx0:rx1, rz0:rz1].any():
                continue
            canvas[rx0:rx1, rz0:rz1] = label
            rooms.append(Room(label, kind, [rect]))
            break
    return canvas, rooms


def _room_kinds(rng: np.random.Generator, n_rooms: int) -> list[str]:
    if n_rooms == 1:
        return [str(rng.choice(["living", "bedroom", "kitchen", "living", "bedroom", "bathroom"]))]
    first = str(rng.choice(["living", "bedroom", "kitchen"]))
    others = [k for k in ROOM_KINDS if k != first]
    rest = list(rng.permutation(others))[: n_rooms - 1]
    return [first] + [str(k) for k in rest]


def _crop(canvas: np.ndarray, rooms: list[Room], margin: int = 2) -> np.ndarray:
    xs, zs = np.nonzero(canvas)
    ox, oz = xs.min() - margin, zs.min() - margin
    labels = canvas[ox:xs.max() + margin + 1, oz:zs.max() + margin + 1].copy()
    for room in rooms:
        room.rects = [(x0 - ox, z0 - oz, x1 - ox, z1 - oz) for x0, z0, x1, z1 in room.rects]
    return labels


def _shared_edges(labels: np.ndarray, a: int, b: int) -> list[tuple[int, int, int]]:
    """(axis, line, position) of every grid edge between rooms a and b."""
    edges = []
    left, right = labels[:-1, :], labels[1:, :]
    for ix, iz in zip(*np.nonzero(((left == a) & (right == b)) | ((left == b) & (right == a)))):
        edges.append((0, int(ix) + 1, int(iz)))
    down, up = labels[:, :-1], labels[:, 1:]
    for ix, iz in zip(*np.nonzero(((down == a) & (up == b)) | ((down == b) & (up == a)))):
        edges.append((1, int(iz) + 1, int(ix)))
    return edges


def _make_doors(rng: np.random.Generator, labels: np.ndarray, rooms: list[Room]) -> list[Door]:
    doors = []
    for i, ra in enumerate(rooms):
        for rb in rooms[i + 1:]:
            edges = _shared_edges(labels, ra.label, rb.label)
            if len(edges) < DOOR_CELLS + 2:
                continue
            axis, line = edges[0][0], edges[0][1]
            positions = sorted(p for ax, ln, p in edges if ax == axis and ln == line)
            start = int(rng.integers(positions[0] + 1, positions[-1] - DOOR_CELLS + 1))
            doors.append(Door((ra.label, rb.label), axis, line, start, start + DOOR_CELLS))
    return doors


def _in_door(doors: list[Door], axis: int, line: int, pos: int) -> bool:
    return any(d.axis == axis and d.line == line and d.start <= pos < d.stop for d in doors)


def _wall_boxes(labels: np.ndarray, doors: list[Door], height: float) -> list[WallBox]:
    """Half-thick wall boxes on the room side of every non-door edge where the label changes."""
    h = WALL_T / 2
    walls: list[WallBox] = []
    padded = np.pad(labels, 1)
    for axis in (0, 1):
        grid = padded if axis == 0 else padded.T  # rows: the axis across which the edge lies
        for line in range(grid.shape[0] - 1):
            before, after = grid[line], grid[line + 1]
            runs: list[tuple[int, int, int, int]] = []  # (start, stop, room_before, room_after)
            for pos in range(1, grid.shape[1] - 1):
                a, b = int(before[pos]), int(after[pos])
                cell_pos, cell_line = pos - 1, line  # padded -> plan coordinates
                if a == b or _in_door(doors, axis, cell_line, cell_pos):
                    continue
                if runs and runs[-1][1] == cell_pos and runs[-1][2:] == (a, b):
                    runs[-1] = (runs[-1][0], cell_pos + 1, a, b)
                else:
                    runs.append((cell_pos, cell_pos + 1, a, b))
            for start, stop, a, b in runs:
                c, s0, s1 = line * CELL, start * CELL, stop * CELL
                for room, (c0, c1) in ((a, (c - h, c)), (b, (c, c + h))):
                    if room == 0:
                        continue
                    if axis == 0:
                        walls.append(WallBox((c0, 0.0, s0), (c1, height, s1), room))
                    else:
                        walls.append(WallBox((s0, 0.0, c0), (s1, height, c1), room))
    for door in doors:  # lintels above doorways, one on each side
        c, s0, s1 = door.line * CELL, door.start * CELL, door.stop * CELL
        for room, (c0, c1) in zip(door.rooms_by_side(labels), ((c - h, c), (c, c + h))):
            if door.axis == 0:
                walls.append(WallBox((c0, DOOR_TOP, s0), (c1, height, s1), room))
            else:
                walls.append(WallBox((s0, DOOR_TOP, c0), (s1, height, c1), room))
    return walls


def make_floorplan(rng: np.random.Generator) -> FloorPlan:
    n_rooms = int(rng.choice([1, 1, 2, 2, 3]))
    canvas, rooms = _place_rooms(rng, n_rooms)
    labels = _crop(canvas, rooms)
    doors = _make_doors(rng, labels, rooms)
    height = float(rng.uniform(2.5, 3.1))
    plan = FloorPlan(labels, rooms, doors, height)
    plan.walls = _wall_boxes(labels, doors, height)
    return plan

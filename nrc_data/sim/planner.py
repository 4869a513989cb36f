"""The heuristic planner: an agent that explores a scene with discrete actions.

It picks a goal in free space it has not visited yet, follows the shortest path to it on a
0.25 m free-space grid, and acts: ``RotateLeft`` / ``RotateRight`` until it faces the path,
``MoveAhead`` when the step is clear, a turn where it is blocked, a new goal when it arrives
or gets stuck. Optional ``LookUp`` / ``LookDown`` tilt the camera. Free space is measured on
a fine clearance map, so the camera never comes within the agent radius of a wall or object.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from nrc_data.run.errors import ConfigError
from nrc_data.run.typed import check_ranges

from .furnish import RES
from .layout import CELL
from .scene import Scene

ACTIONS = ("MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown")
_NEIGHBOURS = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]


@dataclass(frozen=True)
class PlannerConfig:
    move_step: float = 0.25
    """metres per MoveAhead; in (0, inf)"""
    rotate_step: float = 30.0
    """degrees per RotateLeft / RotateRight, a divisor of 360; in (0, 180]"""
    look_step: float = 30.0
    """degrees per LookUp / LookDown; in (-inf, inf)"""
    look_updown: bool = False
    """let the planner tilt the camera too (LookUp / LookDown)

    Now and then, the pitch within +-look_step."""
    agent_radius: float = 0.2
    """the agent's body: the camera stays at least this far from walls and furniture; in (0, inf)"""
    camera_height: float = 1.5
    """metres above the floor; in (-inf, inf)"""

    def __post_init__(self):
        check_ranges(self)  # the ranges the docstrings state; below, what a range cannot say
        if 360 % self.rotate_step:
            raise ConfigError("rotate_step", f"must divide 360, got {self.rotate_step}")


@dataclass(frozen=True)
class AgentState:
    x: float
    z: float
    yaw: float  # degrees, 0 looks along +z, positive turns left
    pitch: float = 0.0  # degrees, positive looks down


class GridSpace:
    """Where the agent may stand: a coarse 0.25 m grid for path search (cells whose centre is
    free, ``coarse`` (NX, NZ) bool, cell (0, 0) starting at ``origin``) and a point test
    ``clear(x, z)`` for collisions. Subclasses say what free means."""

    def __init__(self, coarse: np.ndarray, origin: tuple[float, float] = (0.0, 0.0)):
        self.coarse, self.origin = coarse, origin

    def clear(self, x: float, z: float) -> bool:
        raise NotImplementedError

    def segment_clear(self, x0: float, z0: float, x1: float, z1: float) -> bool:
        n = max(2, int(math.ceil(math.hypot(x1 - x0, z1 - z0) / (RES / 2))) + 1)
        return all(self.clear(x0 + (x1 - x0) * s, z0 + (z1 - z0) * s) for s in np.linspace(0, 1, n))

    def cell_of(self, x: float, z: float) -> tuple[int, int]:
        return int((x - self.origin[0]) // CELL), int((z - self.origin[1]) // CELL)

    def centre(self, cell: tuple[int, int]) -> tuple[float, float]:
        return self.origin[0] + (cell[0] + 0.5) * CELL, self.origin[1] + (cell[1] + 0.5) * CELL

    def distances(self, sources: list[tuple[int, int]]) -> np.ndarray:
        """Grid steps from the nearest source to every coarse cell (8-connected, no corner
        cutting); -1 where unreachable."""
        dist = np.full(self.coarse.shape, -1, np.int32)
        queue = deque()
        for s in sources:
            dist[s] = 0
            queue.append(s)
        nx, nz = self.coarse.shape
        while queue:
            i, k = queue.popleft()
            for di, dk in _NEIGHBOURS:
                a, b = i + di, k + dk
                if not (0 <= a < nx and 0 <= b < nz) or dist[a, b] >= 0 or not self.coarse[a, b]:
                    continue
                if di and dk and not (self.coarse[i + di, k] and self.coarse[i, k + dk]):
                    continue
                dist[a, b] = dist[i, k] + 1
                queue.append((a, b))
        return dist

    def largest_component(self) -> list[tuple[int, int]]:
        """The coarse free cells of the largest connected region, in grid order."""
        seen = np.zeros(self.coarse.shape, bool)
        best: list[tuple[int, int]] = []
        for cell in zip(*np.nonzero(self.coarse)):
            if seen[cell]:
                continue
            reach = self.distances([cell]) >= 0
            seen |= reach
            cells = [tuple(int(c) for c in p) for p in zip(*np.nonzero(reach))]
            if len(cells) > len(best):
                best = cells
        return best


class FreeSpace(GridSpace):
    """Free space of a procedural scene: a fine clearance map (metres to the nearest wall or
    furniture) and the coarse cells whose centre clears the agent with a margin."""

    def __init__(self, scene: Scene, radius: float):
        self.radius = radius
        free = (~scene.occupancy.blocked).astype(np.uint8)
        self.clearance = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * RES
        # A cell's centre stands for any point in it, and obstacles are rasterised outwards:
        # ask for 1.5 cells more than the radius so the real distance is at least the radius.
        self.need = radius + 1.5 * RES
        f = int(round(CELL / RES))
        nx, nz = self.clearance.shape[0] // f, self.clearance.shape[1] // f
        centres = self.clearance[f // 2::f, f // 2::f][:nx, :nz]
        super().__init__(centres >= self.need + 0.05)

    def clear(self, x: float, z: float) -> bool:
        i, k = int(math.floor(x / RES)), int(math.floor(z / RES))
        if not (0 <= i < self.clearance.shape[0] and 0 <= k < self.clearance.shape[1]):
            return False
        return bool(self.clearance[i, k] >= self.need)


class ReachableSpace(GridSpace):
    """Free space known only as reachable grid positions (AI2-THOR's GetReachablePositions):
    a point is clear within ``tolerance`` of one of them; the simulator has the last word."""

    def __init__(self, positions: list[tuple[float, float]], tolerance: float = 0.18):
        if not positions:
            raise ValueError("no reachable positions")
        pts = np.array(positions, float)
        origin = (float(pts[:, 0].min()) - CELL / 2, float(pts[:, 1].min()) - CELL / 2)
        cells = np.floor((pts - origin) / CELL).astype(int)
        coarse = np.zeros(cells.max(0) + 1, bool)
        coarse[cells[:, 0], cells[:, 1]] = True
        super().__init__(coarse, origin)
        self.points, self.tolerance = pts, tolerance

    def clear(self, x: float, z: float) -> bool:
        return bool((np.hypot(self.points[:, 0] - x, self.points[:, 1] - z) <= self.tolerance).any())


def start_states(free: GridSpace, n_videos: int, rotate_step: float, rng: np.random.Generator) -> list[AgentState]:
    """Distinct start poses, one per video; video v's start does not depend on n_videos."""
    cells = free.largest_component()
    if not cells:
        raise RuntimeError("scene has no free space for the agent")
    order = rng.permutation(len(cells))
    headings = int(360 // rotate_step)
    yaws = rng.integers(headings, size=len(cells))
    starts = []
    for v in range(n_videos):
        k = order[v % len(cells)]
        x, z = free.centre(cells[k])
        starts.append(AgentState(x, z, float((yaws[k] + v // len(cells)) % headings * rotate_step)))
    return starts


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def step(state: AgentState, action: str, cfg: PlannerConfig) -> AgentState:
    """The state after ``action`` (no collision check: the planner only chooses clear moves)."""
    if action == "MoveAhead":
        y = math.radians(state.yaw)
        return AgentState(state.x + cfg.move_step * math.sin(y), state.z + cfg.move_step * math.cos(y), state.yaw, state.pitch)
    if action == "RotateLeft":
        return AgentState(state.x, state.z, (state.yaw + cfg.rotate_step) % 360.0, state.pitch)
    if action == "RotateRight":
        return AgentState(state.x, state.z, (state.yaw - cfg.rotate_step) % 360.0, state.pitch)
    if action == "LookUp":
        return AgentState(state.x, state.z, state.yaw, state.pitch - cfg.look_step)
    if action == "LookDown":
        return AgentState(state.x, state.z, state.yaw, state.pitch + cfg.look_step)
    raise ValueError(f"unknown action {action!r}")


class Explorer:
    """Chooses one action at a time for one video."""

    def __init__(self, free: GridSpace, cfg: PlannerConfig, rng: np.random.Generator):
        self.free, self.cfg, self.rng = free, cfg, rng
        self.visited = np.zeros(free.coarse.shape, bool)
        self.goal: tuple[int, int] | None = None
        self.to_goal: np.ndarray | None = None
        self.stuck = 0
        self.detour: float | None = None  # a clear heading to take when the path is blocked

    def _visit(self, state: AgentState) -> None:
        i, k = self.free.cell_of(state.x, state.z)
        r = int(round(1.0 / CELL))
        self.visited[max(i - r, 0):i + r + 1, max(k - r, 0):k + r + 1] = True

    def _new_goal(self, state: AgentState) -> None:
        here = self._nearest_free_cell(state)
        reach = self.free.distances([here]) >= 0
        candidates = np.argwhere(reach & ~self.visited)
        if len(candidates) == 0:  # everything seen: start a new round of exploration
            self.visited[:] = False
            self._visit(state)
            candidates = np.argwhere(reach & ~self.visited)
            if len(candidates) == 0:
                candidates = np.argwhere(reach)
        self.goal = tuple(int(c) for c in candidates[self.rng.integers(len(candidates))])
        self.to_goal = self.free.distances([self.goal])
        self.stuck = 0
        self.detour = None

    def _nearest_free_cell(self, state: AgentState) -> tuple[int, int]:
        i, k = self.free.cell_of(state.x, state.z)
        best, best_d = None, math.inf
        for di in (-1, 0, 1):
            for dk in (-1, 0, 1):
                a, b = i + di, k + dk
                if 0 <= a < self.free.coarse.shape[0] and 0 <= b < self.free.coarse.shape[1] and self.free.coarse[a, b]:
                    cx, cz = self.free.centre((a, b))
                    d = math.hypot(cx - state.x, cz - state.z)
                    if d < best_d:
                        best, best_d = (a, b), d
        return best if best is not None else (i, k)

    def _waypoint(self, state: AgentState) -> tuple[float, float]:
        """The farthest of the next few path cells that the agent can walk to in a line."""
        cell = self._nearest_free_cell(state)
        dist = self.to_goal
        target = self.free.centre(cell)
        for _ in range(4):
            i, k = cell
            options = [(i + di, k + dk) for di, dk in _NEIGHBOURS
                       if 0 <= i + di < dist.shape[0] and 0 <= k + dk < dist.shape[1] and 0 <= dist[i + di, k + dk] < dist[cell]]
            if not options:
                break
            cell = min(options, key=lambda c: (dist[c], c))
            centre = self.free.centre(cell)
            if not self.free.segment_clear(state.x, state.z, *centre):
                break
            target = centre
        return target

    def _clear_ahead(self, state: AgentState) -> bool:
        nxt = step(state, "MoveAhead", self.cfg)
        return self.free.segment_clear(state.x, state.z, nxt.x, nxt.z)

    def act(self, state: AgentState) -> str:
        self._visit(state)
        cfg = self.cfg
        if cfg.look_updown and self.rng.random() < 0.08:
            if state.pitch > 0:
                return "LookUp"
            if state.pitch < 0:
                return "LookDown"
            return "LookUp" if self.rng.random() < 0.5 else "LookDown"
        if self.goal is None or self.stuck > 6:
            self._new_goal(state)
        gx, gz = self.free.centre(self.goal)
        if math.hypot(gx - state.x, gz - state.z) < 0.4 or self.to_goal[self._nearest_free_cell(state)] < 0:
            self._new_goal(state)
        if self.detour is None:
            wx, wz = self._waypoint(state)
            desired = math.degrees(math.atan2(wx - state.x, wz - state.z))
            if abs(_wrap(desired - state.yaw)) <= cfg.rotate_step / 2 + 1e-6:
                if self._clear_ahead(state):
                    return "MoveAhead"
                self.stuck += 1
                self.detour = self._clear_heading_near(state, desired)
            else:
                return self._turn_towards(state, desired)
        if self.detour is not None and abs(_wrap(self.detour - state.yaw)) > 1e-6:
            return self._turn_towards(state, self.detour)
        self.detour = None  # facing the detour heading: step once, then aim at the path again
        return "MoveAhead" if self._clear_ahead(state) else self._turn_towards(state, state.yaw + 180.0)

    def _turn_towards(self, state: AgentState, heading: float) -> str:
        return "RotateLeft" if _wrap(heading - state.yaw) > 0 else "RotateRight"

    def _clear_heading_near(self, state: AgentState, desired: float) -> float | None:
        """The reachable heading (a whole number of rotate steps away) closest to ``desired``
        in which a step is clear, or None if every heading is blocked."""
        step_deg = self.cfg.rotate_step
        options = [state.yaw + n * step_deg for n in range(1, int(360 // step_deg))]
        options.sort(key=lambda h: (abs(_wrap(h - desired)), abs(_wrap(h - state.yaw))))
        for heading in options:
            if self._clear_ahead(AgentState(state.x, state.z, heading % 360.0, state.pitch)):
                return heading % 360.0
        return None


def plan_video(free: GridSpace, start: AgentState, n_actions: int, cfg: PlannerConfig,
               rng: np.random.Generator) -> tuple[list[AgentState], list[str]]:
    """``n_actions`` states and the action taken after each: frame t sees states[t]."""
    explorer = Explorer(free, cfg, rng)
    states, actions = [], []
    state = start
    for _ in range(n_actions):
        action = explorer.act(state)
        states.append(state)
        actions.append(action)
        state = step(state, action, cfg)
    return states, actions

"""A procedural scene: floor plan, walls, furniture, materials and lights, as box arrays.

``make_scene(seed, index)`` depends on nothing else, so any scene can be made alone on any
machine: the generator is seeded from (seed, index) only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .furnish import OccupancyGrid, furnish
from .layout import CELL, FloorPlan, make_floorplan
from .materials import Material, make_material, material_arrays
from .objects import CLASS_IDS

SLAB = 0.05  # thickness of floor and ceiling boxes
WALL_MATERIALS = ("plaster", "plaster", "painted", "tiles")
FLOOR_MATERIALS = {"living": ("wood", "carpet", "tiles"), "bedroom": ("wood", "carpet"),
                   "kitchen": ("tiles", "wood"), "bathroom": ("tiles",)}


@dataclass
class Scene:
    """Boxes lo, hi (N, 3) with their instance (N,) and material (N,); per instance a class."""

    index: int
    plan: FloorPlan
    lo: np.ndarray
    hi: np.ndarray
    box_instance: np.ndarray
    box_material: np.ndarray
    materials: dict[str, np.ndarray]  # material_arrays(): base, alt, pattern, scale
    instance_class: dict[int, str]  # instance id -> class name
    light_dirs: np.ndarray  # (2, 3) unit vectors towards the key and fill lights
    light_weights: np.ndarray  # (3,) ambient, key, fill
    occupancy: OccupancyGrid
    footprints: list[tuple[float, float, float, float]]  # furniture (x0, z0, x1, z1)

    @property
    def n_instances(self) -> int:
        return len(self.instance_class)


def scene_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The generator of one scene (stream 0) or of one of its videos (stream 1 + video)."""
    return np.random.default_rng([seed, index, stream])


def make_scene(seed: int, index: int) -> Scene:
    rng = scene_rng(seed, index)
    plan = make_floorplan(rng)
    placed, occupancy = furnish(plan, rng)

    boxes: list[tuple[np.ndarray, np.ndarray, int, int]] = []  # lo, hi, instance, material
    materials: list[Material] = []
    instance_class: dict[int, str] = {}

    def new_instance(class_name: str) -> int:
        iid = len(instance_class) + 1
        instance_class[iid] = class_name
        return iid

    def new_material(kind: str) -> int:
        materials.append(make_material(rng, kind))
        return len(materials) - 1

    wall_material = {room.label: new_material(str(rng.choice(WALL_MATERIALS))) for room in plan.rooms}
    for wall in plan.walls:
        boxes.append((np.array(wall.lo), np.array(wall.hi), new_instance("Wall"), wall_material[wall.room]))
    ceiling_material = new_material("plaster")
    for room in plan.rooms:
        floor_id, ceiling_id = new_instance("Floor"), new_instance("Ceiling")
        floor_mat = new_material(str(rng.choice(FLOOR_MATERIALS[room.kind])))
        for x0, z0, x1, z1 in room.rects:
            boxes.append((np.array([x0 * CELL, -SLAB, z0 * CELL]), np.array([x1 * CELL, 0.0, z1 * CELL]), floor_id, floor_mat))
            boxes.append((np.array([x0 * CELL, plan.height, z0 * CELL]),
                          np.array([x1 * CELL, plan.height + SLAB, z1 * CELL]), ceiling_id, ceiling_material))
    footprints = []
    for obj in placed:
        iid = new_instance(obj.model.category)
        role_material = [new_material(kind) for kind in obj.model.roles]
        for lo, hi, role in obj.world_boxes():
            boxes.append((lo, hi, iid, role_material[role]))
        if obj.base_y == 0.0:
            footprints.append(obj.footprint())

    azimuth, elevation = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(35), math.radians(70))
    key = np.array([math.cos(elevation) * math.cos(azimuth), math.sin(elevation), math.cos(elevation) * math.sin(azimuth)])
    fill = np.array([-key[0], 0.3, -key[2]])
    fill /= np.linalg.norm(fill)
    ambient = rng.uniform(0.35, 0.5)
    return Scene(
        index=index,
        plan=plan,
        lo=np.array([b[0] for b in boxes], np.float64),
        hi=np.array([b[1] for b in boxes], np.float64),
        box_instance=np.array([b[2] for b in boxes], np.int32),
        box_material=np.array([b[3] for b in boxes], np.int32),
        materials=material_arrays(materials),
        instance_class=instance_class,
        light_dirs=np.stack([key, fill]).astype(np.float32),
        light_weights=np.array([ambient, 0.75 * (1 - ambient) + 0.2, 0.25], np.float32),
        occupancy=occupancy,
        footprints=footprints,
    )


def class_ids(scene: Scene) -> np.ndarray:
    """(n_instances + 1,) class id per instance id (index 0 = void -> 0)."""
    out = np.zeros(scene.n_instances + 1, np.uint16)
    for iid, name in scene.instance_class.items():
        out[iid] = CLASS_IDS[name]
    return out


"""Procedural scenes: deterministic, varied, and physically sensible."""

import numpy as np
import pytest

from nrc_data.sim import objects
from nrc_data.sim.layout import CELL
from nrc_data.sim.scene import make_scene

SCENES = [make_scene(11, i) for i in range(24)]


def test_same_seed_and_index_give_the_same_scene_and_others_differ():
    a, b = make_scene(11, 3), make_scene(11, 3)
    for name in ("lo", "hi", "box_instance", "box_material"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.instance_class == b.instance_class
    c = make_scene(11, 4)
    assert a.lo.shape != c.lo.shape or not np.array_equal(a.lo, c.lo)


def test_rooms_span_3_to_8_m_and_some_scenes_join_rooms_by_doors():
    for scene in SCENES:
        for room in scene.plan.rooms:
            for x0, z0, x1, z1 in room.rects:
                assert 3.0 <= (x1 - x0) * CELL <= 8.0 and 3.0 <= (z1 - z0) * CELL <= 8.0
    multi = [s for s in SCENES if len(s.plan.rooms) > 1]
    assert multi and all(len(s.plan.doors) >= len(s.plan.rooms) - 1 for s in multi)


def test_at_least_15_furniture_categories_each_of_several_boxes():
    seen = {name for s in SCENES for name in s.instance_class.values()} - set(objects.STRUCTURE_CLASSES)
    assert len(seen) >= 15
    rng = np.random.default_rng(0)
    for category in objects.FURNITURE_CLASSES:
        assert len(objects.build(category, rng).parts) >= 3, category


def test_instances_of_a_category_vary_in_size_and_colour():
    sizes = {objects.build("Sofa", np.random.default_rng(i)).size for i in range(5)}
    assert len(sizes) == 5
    scene = max(SCENES, key=lambda s: len(s.instance_class))
    floors = {tuple(scene.materials["base"][m]) for m, i in zip(scene.box_material, scene.box_instance)
              if scene.instance_class[int(i)] == "Floor"}
    assert len(floors) == len([1 for c in scene.instance_class.values() if c == "Floor"])


def _overlap(lo_a, hi_a, lo_b, hi_b, tol=1e-9):
    return bool(np.all(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b) > tol))


@pytest.mark.parametrize("scene", SCENES[:12], ids=lambda s: f"scene{s.index}")
def test_furniture_never_interpenetrates_and_stands_on_something(scene):
    structure = {i for i, c in scene.instance_class.items() if c in objects.STRUCTURE_CLASSES}
    furniture = [k for k, i in enumerate(scene.box_instance) if int(i) not in structure]
    walls = [k for k, i in enumerate(scene.box_instance) if scene.instance_class[int(i)] == "Wall"]
    for n, a in enumerate(furniture):
        for b in furniture[n + 1:] + walls:
            if scene.box_instance[a] != scene.box_instance[b]:
                assert not _overlap(scene.lo[a], scene.hi[a], scene.lo[b], scene.hi[b]), (
                    scene.instance_class[int(scene.box_instance[a])], scene.instance_class[int(scene.box_instance[b])])
    for iid in {int(scene.box_instance[k]) for k in furniture}:
        bottom = scene.lo[scene.box_instance == iid][:, 1].min()
        tops = {0.0} | {round(float(y), 9) for y in scene.hi[:, 1]}
        assert round(float(bottom), 9) in tops  # on the floor, or on a supporter's top


def test_furniture_stays_inside_its_rooms():
    for scene in SCENES:
        labels = scene.plan.labels
        for x0, z0, x1, z1 in scene.footprints:
            cells = labels[int(x0 // CELL):int(np.ceil(x1 / CELL)), int(z0 // CELL):int(np.ceil(z1 / CELL))]
            assert (cells > 0).all()

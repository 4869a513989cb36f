"""Furniture placement: physically sensible, inside the rooms."""

import numpy as np
import pytest
from conftest import generated_scenes

from nrc_data.sim import objects
from nrc_data.sim.layout import CELL

SCENES = generated_scenes()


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

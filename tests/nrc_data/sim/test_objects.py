"""Furniture categories: many, each of several boxes, their instances varied."""

import numpy as np
from conftest import generated_scenes

from nrc_data.sim import objects

SCENES = generated_scenes()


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

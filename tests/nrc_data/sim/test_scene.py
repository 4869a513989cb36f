"""Procedural scenes: the same seed and index give the same scene, others differ."""

import numpy as np

from nrc_data.sim.scene import make_scene


def test_same_seed_and_index_give_the_same_scene_and_others_differ():
    a, b = make_scene(11, 3), make_scene(11, 3)
    for name in ("lo", "hi", "box_instance", "box_material"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.instance_class == b.instance_class
    c = make_scene(11, 4)
    assert a.lo.shape != c.lo.shape or not np.array_equal(a.lo, c.lo)

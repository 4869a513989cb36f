"""Floor plans: rooms of a sensible size, joined by doors."""

from conftest import generated_scenes

from nrc_data.sim.layout import CELL

SCENES = generated_scenes()


def test_rooms_span_3_to_8_m_and_some_scenes_join_rooms_by_doors():
    for scene in SCENES:
        for room in scene.plan.rooms:
            for x0, z0, x1, z1 in room.rects:
                assert 3.0 <= (x1 - x0) * CELL <= 8.0 and 3.0 <= (z1 - z0) * CELL <= 8.0
    multi = [s for s in SCENES if len(s.plan.rooms) > 1]
    assert multi and all(len(s.plan.doors) >= len(s.plan.rooms) - 1 for s in multi)

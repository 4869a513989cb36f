"""The heuristic planner: explores, and never walks into walls or furniture."""

import math

import numpy as np
import pytest

from nrc_data.sim.layout import CELL
from nrc_data.sim.planner import FreeSpace, PlannerConfig, plan_video, start_states, step
from nrc_data.sim.scene import make_scene, scene_rng

CFG = PlannerConfig()


def obstacles(scene):
    """(x0, z0, x1, z1) of every wall standing on the floor and every furniture footprint."""
    walls = [(lo[0], lo[2], hi[0], hi[2]) for lo, hi, i in zip(scene.lo, scene.hi, scene.box_instance)
             if scene.instance_class[int(i)] == "Wall" and lo[1] <= 0.0]
    return np.array(walls + list(scene.footprints))


def distance_to_rects(x, z, rects):
    dx = np.maximum(np.maximum(rects[:, 0] - x, 0), x - rects[:, 2])
    dz = np.maximum(np.maximum(rects[:, 1] - z, 0), z - rects[:, 3])
    return np.hypot(dx, dz).min()


@pytest.mark.parametrize("index", range(6))
def test_agent_keeps_its_radius_from_every_obstacle_along_the_whole_path(index):
    scene = make_scene(5, index)
    free = FreeSpace(scene, CFG.agent_radius)
    rects = obstacles(scene)
    start = start_states(free, 1, CFG.rotate_step, scene_rng(5, index, 1))[0]
    states, actions = plan_video(free, start, 150, CFG, scene_rng(5, index, 2))
    assert len(states) == len(actions) == 150
    for a, b in zip(states, states[1:] + [step(states[-1], actions[-1], CFG)]):
        for s in np.linspace(0, 1, 6):
            x, z = a.x + (b.x - a.x) * s, a.z + (b.z - a.z) * s
            assert distance_to_rects(x, z, rects) >= CFG.agent_radius
            assert scene.plan.labels[int(x // CELL), int(z // CELL)] > 0  # inside the rooms


def test_actions_move_and_turn_by_the_configured_steps():
    scene = make_scene(5, 1)
    free = FreeSpace(scene, CFG.agent_radius)
    start = start_states(free, 1, CFG.rotate_step, scene_rng(5, 1, 1))[0]
    states, actions = plan_video(free, start, 100, CFG, scene_rng(5, 1, 2))
    for a, b, action in zip(states, states[1:], actions):
        moved = math.hypot(b.x - a.x, b.z - a.z)
        turned = (b.yaw - a.yaw + 180) % 360 - 180
        if action == "MoveAhead":
            assert moved == pytest.approx(0.25) and turned == 0
        else:
            assert moved == 0 and turned == pytest.approx(30.0 if action == "RotateLeft" else -30.0)
    assert {s.yaw % 30 for s in states} == {0.0}


def test_planner_explores_rather_than_standing_still():
    scene = make_scene(5, 2)
    free = FreeSpace(scene, CFG.agent_radius)
    start = start_states(free, 1, CFG.rotate_step, scene_rng(5, 2, 1))[0]
    states, actions = plan_video(free, start, 300, CFG, scene_rng(5, 2, 2))
    cells = {(int(s.x // 0.5), int(s.z // 0.5)) for s in states}
    assert actions.count("MoveAhead") > 120
    assert len(cells) > 25  # distinct half-metre cells visited
    dithering = sum({a, b} == {"RotateLeft", "RotateRight"} for a, b in zip(actions, actions[1:]))
    assert dithering < 0.05 * len(actions)  # it turns with purpose, not left-right-left


def test_each_video_starts_from_its_own_pose_whatever_the_video_count():
    scene = make_scene(5, 3)
    free = FreeSpace(scene, CFG.agent_radius)
    ten = start_states(free, 10, 30.0, scene_rng(5, 3, 1))
    three = start_states(free, 3, 30.0, scene_rng(5, 3, 1))
    assert len({(s.x, s.z, s.yaw) for s in ten}) == 10
    assert ten[:3] == three


def test_look_up_and_down_stay_within_one_step_of_level():
    scene = make_scene(5, 4)
    cfg = PlannerConfig(look_updown=True)
    free = FreeSpace(scene, cfg.agent_radius)
    start = start_states(free, 1, cfg.rotate_step, scene_rng(5, 4, 1))[0]
    states, actions = plan_video(free, start, 200, cfg, scene_rng(5, 4, 2))
    assert {"LookUp", "LookDown"} & set(actions)
    assert {s.pitch for s in states} <= {-30.0, 0.0, 30.0}


def test_bad_planner_settings_are_refused():
    with pytest.raises(ValueError, match="divide 360"):
        PlannerConfig(rotate_step=7)

"""The ray caster against closed forms and against a brute-force reference."""

import numpy as np
import pytest

from nrc_data.geometry.camera import intrinsics_from_fov, pixel_directions, pose_from_heading
from nrc_data.sim.materials import Material, material_arrays
from nrc_data.sim.objects import CLASS_IDS
from nrc_data.sim.render import BoxRenderer
from nrc_data.sim.scene import Scene, make_scene


def box_scene(boxes, classes):
    """A Scene of bare boxes: boxes [(lo, hi, instance)], classes {instance: class name}."""
    mats = material_arrays([Material((0.5, 0.5, 0.5), (0.5, 0.5, 0.5), 0, 1.0)])
    return Scene(
        index=0, plan=None,
        lo=np.array([b[0] for b in boxes], float), hi=np.array([b[1] for b in boxes], float),
        box_instance=np.array([b[2] for b in boxes], np.int32), box_material=np.zeros(len(boxes), np.int32),
        materials=mats, instance_class=classes,
        light_dirs=np.array([[0, 1, 0], [1, 0, 0]], np.float32), light_weights=np.array([0.4, 0.5, 0.1], np.float32),
        occupancy=None, footprints=[],
    )


def test_ray_hits_a_known_box_at_its_known_depth():
    scene = box_scene([((-0.5, 1.0, 2.0), (0.5, 2.0, 3.0), 1)], {1: "Cabinet"})
    K = intrinsics_from_fov(32, 32, 60.0)
    out = BoxRenderer(scene, K, 32, 32).render(pose_from_heading([0, 1.5, 0], 0.0))
    # The central pixels look straight down +z and meet the box's face at z = 2.
    assert out.depth[15:17, 15:17] == pytest.approx(2.0, abs=1e-5)
    assert (out.instance[15:17, 15:17] == 1).all()
    assert (out.class_id[15:17, 15:17] == CLASS_IDS["Cabinet"]).all()
    assert out.depth[0, 0] == 0 and out.instance[0, 0] == 0  # nothing there: void


def test_floor_depth_matches_the_closed_form():
    h = 1.5
    scene = box_scene([((-50, -0.1, -50), (50, 0.0, 50), 1)], {1: "Floor"})
    W = H = 40
    K = intrinsics_from_fov(W, H, 90.0)
    out = BoxRenderer(scene, K, W, H).render(pose_from_heading([0, h, 0], 0.0))
    v = np.arange(H) + 0.5
    below = (v - K[1, 2]) > 0
    expected = h * K[1, 1] / (v[below] - K[1, 2])  # z-depth where the ray meets y = 0
    rows = out.depth[below]
    seen = expected < 60  # the floor box ends at z = 50
    np.testing.assert_allclose(rows[seen], np.repeat(expected[seen, None], W, 1), rtol=1e-5)
    assert (out.depth[~below] == 0).all()


def brute_force(scene, K, W, H, pose):
    """Every pixel's ray against every box, one pixel at a time."""
    dirs = pixel_directions(K, W, H).reshape(-1, 3) @ pose[:3, :3].T
    o = pose[:3, 3]
    depth = np.zeros(W * H)
    inst = np.zeros(W * H, int)
    for p, d in enumerate(dirs):
        best = np.inf
        for lo, hi, iid in zip(scene.lo, scene.hi, scene.box_instance):
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - o) / d, (hi - o) / d
            t_near, t_far = np.nanmax(np.minimum(t1, t2)), np.nanmin(np.maximum(t1, t2))
            if t_near <= t_far and t_far > 0 and t_near < best:
                best, inst[p] = max(t_near, 0.0), iid
        depth[p] = best if np.isfinite(best) else 0
    return depth.reshape(H, W), inst.reshape(H, W)


W = H = 24  # the generated scenes' brute-force checks
K24 = intrinsics_from_fov(W, H, 90.0)


def free_space_poses(scene, seed: int, n: int = 3):
    """``n`` poses at random free cells of ``scene``, eye height, any heading, pitched up to 30 degrees."""
    free = np.argwhere(~scene.occupancy.blocked)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        i, k = free[rng.integers(len(free))]
        yield pose_from_heading([(i + 0.5) * 0.05, 1.5, (k + 0.5) * 0.05], rng.uniform(0, 360), rng.uniform(-30, 30))


@pytest.mark.parametrize("index", [0, 5])
def test_renderer_agrees_with_brute_force_in_a_generated_scene(index):
    scene, K = make_scene(3, index), K24
    renderer = BoxRenderer(scene, K, W, H)
    for pose in free_space_poses(scene, index):
        out = renderer.render(pose)
        depth, inst = brute_force(scene, K, W, H, pose)
        np.testing.assert_allclose(out.depth, depth, rtol=1e-4, atol=1e-4)
        # Where two boxes tie at the same depth either may win; elsewhere ids must agree.
        assert (out.instance == inst).mean() > 0.97


def test_rgb_is_shaded_by_the_lights():
    scene = box_scene([((-5, -0.1, -5), (5, 0.0, 5), 1), ((-1, 0, 2), (1, 2, 3), 2)], {1: "Floor", 2: "Cabinet"})
    K = intrinsics_from_fov(32, 32, 90.0)
    out = BoxRenderer(scene, K, 32, 32).render(pose_from_heading([0, 1.5, 0], 0.0))
    floor = out.rgb[out.instance == 1].mean()
    front = out.rgb[out.instance == 2].mean()
    # Same material; the floor faces the key light (+y), the box's front face does not.
    assert floor > front > 0


def test_normals_are_the_seen_faces_in_the_cameras_frame_unit_and_facing_it():
    scene = box_scene([((-5, -0.1, -5), (5, 0.0, 5), 1), ((-1, 0, 2), (1, 2, 3), 2)], {1: "Floor", 2: "Cabinet"})
    K = intrinsics_from_fov(32, 32, 90.0)
    out = BoxRenderer(scene, K, 32, 32, fields=("rgb", "normal")).render(pose_from_heading([0, 1.5, 0], 0.0))
    assert out.normal.shape == (32, 32, 3) and out.normal.dtype == np.float32
    np.testing.assert_allclose(out.normal[out.instance == 2], [[0, 0, -1]] * (out.instance == 2).sum(), atol=1e-6)
    # The floor's normal, world +y, is camera -y (the camera's y points down).
    np.testing.assert_allclose(out.normal[out.instance == 1], [[0, -1, 0]] * (out.instance == 1).sum(), atol=1e-6)
    assert (out.normal[out.instance == 0] == 0).all() and (out.instance == 0).any()
    assert BoxRenderer(scene, K, 32, 32).render(pose_from_heading([0, 1.5, 0], 0.0)).normal is None  # opt-in


def brute_force_normals(scene, K, W, H, pose, inst):
    """Each pixel's hit face's normal, found by testing its ray against the box of its id ``inst``
    alone (the slab it enters last), in the camera's frame and against the ray; 0 where none."""
    dirs = pixel_directions(K, W, H).reshape(-1, 3) @ pose[:3, :3].T
    o = pose[:3, 3]
    normals = np.zeros((W * H, 3))
    for p, (d, iid) in enumerate(zip(dirs, inst.ravel())):
        best = None
        for lo, hi, box_iid in zip(scene.lo, scene.hi, scene.box_instance):
            if box_iid != iid:
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - o) / d, (hi - o) / d
            entry = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf)
            t_near, t_far = entry.max(), np.nanmin(np.maximum(t1, t2))
            if t_near <= t_far and t_far > 0 and (best is None or t_near < best[0]):
                axis = int(np.argmax(entry))
                world = np.zeros(3)
                world[axis] = -np.sign(d[axis])
                best = (t_near, pose[:3, :3].T @ world)
        if best is not None:
            normals[p] = best[1]
    return normals.reshape(H, W, 3)


@pytest.mark.parametrize("index", [0, 5])
def test_normals_agree_with_brute_force_in_a_generated_scene(index):
    scene, K = make_scene(3, index), K24
    renderer = BoxRenderer(scene, K, W, H, fields=("rgb", "inst", "normal"))
    for pose in free_space_poses(scene, index):
        out = renderer.render(pose)
        expected = brute_force_normals(scene, K, W, H, pose, out.instance)
        # Where a ray grazes an edge (two faces at one depth) either face may win; elsewhere they agree.
        same = np.abs(out.normal - expected).max(-1) < 1e-5
        assert same.mean() > 0.97
        rays = pixel_directions(K, W, H)
        seen = out.instance > 0
        np.testing.assert_allclose(np.linalg.norm(out.normal[seen], axis=-1), 1, atol=1e-6)
        assert ((out.normal * rays).sum(-1)[seen] < 0).all()  # facing the camera

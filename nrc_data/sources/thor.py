"""AI2-THOR / ProcTHOR metadata to the contract's pose and intrinsics.

THOR (Unity) is left-handed: x right, y up, z forward. With yaw theta = rotation.y and pitch
phi = cameraHorizon (positive looks down): forward f = (sin t cos p, -sin p, cos t cos p),
right r = (cos t, 0, -sin t), up u = (sin t sin p, cos p, cos t sin p). Flipping world z
(M = diag(1, 1, -1)) gives a right-handed world with y up, in which the OpenCV camera's
rotation is [M r, -M u, M f] (determinant +1). ``fieldOfView`` is vertical.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import zlib
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np

from nrc_data.contract.codecs import SOURCE_JPEG_QUALITY
from nrc_data.contract.fields import DEPTH, INST, RGB
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore
from nrc_data.run.executor import ExecutorConfig
from nrc_data.sim.objects import CLASS_IDS
from nrc_data.sim.planner import AgentState, Explorer, PlannerConfig, ReachableSpace, start_states
from nrc_data.sources.driver import SceneJob, write_scenes
from nrc_data.sources.imports import IngestOptions

FLIP_Z = np.diag([1.0, 1.0, -1.0])
THOR_MISSING = "`format` ai2thor needs AI2-THOR: pip install 'nrc[thor]' (ai2thor)"


def thor_intrinsics(fov_deg: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K from THOR's vertical field of view: fx = fy = (H/2) / tan(fov/2)."""
    f = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def thor_cam2world(camera_position: dict, rotation_y_deg: float, horizon_deg: float) -> np.ndarray:
    """(4, 4) OpenCV cam2world in the z-flipped THOR world, from metadata["cameraPosition"],
    agent rotation y and cameraHorizon (degrees)."""
    t, p = math.radians(rotation_y_deg), math.radians(horizon_deg)
    f = np.array([math.sin(t) * math.cos(p), -math.sin(p), math.cos(t) * math.cos(p)])
    r = np.array([math.cos(t), 0.0, -math.sin(t)])
    u = np.array([math.sin(t) * math.sin(p), math.cos(p), math.cos(t) * math.sin(p)])
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = FLIP_Z @ r, -(FLIP_Z @ u), FLIP_Z @ f
    pose[:3, 3] = FLIP_Z @ np.array([camera_position["x"], camera_position["y"], camera_position["z"]], float)
    return pose


def from_event_metadata(metadata: dict, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, cam2world) of a THOR event's metadata."""
    agent = metadata["agent"]
    pose = thor_cam2world(metadata["cameraPosition"], agent["rotation"]["y"], agent["cameraHorizon"])
    return thor_intrinsics(metadata["fov"], width, height), pose


# --- the live backend: the planner drives a THOR controller ------------------------------------
#
# The planner works in the z-flipped (right-handed) world, where its yaw psi relates to THOR's
# rotation.y theta by psi = 180 - theta (forward (sin psi, cos psi) = (sin theta, -cos theta)),
# so the planner's RotateLeft (psi up) is THOR's RotateLeft (theta down) and the names carry
# over unchanged.

STRUCTURE = {"wall": "Wall", "floor": "Floor", "ceiling": "Ceiling"}


def planner_yaw(rotation_y_deg: float) -> float:
    """The planner's yaw (nrc_data.geometry.camera's convention) of a THOR agent's rotation.y."""
    return (180.0 - rotation_y_deg) % 360.0


def _agent_state(metadata: dict):
    agent = metadata["agent"]
    return AgentState(agent["position"]["x"], -agent["position"]["z"], planner_yaw(agent["rotation"]["y"]),
                      agent["cameraHorizon"])


def thor_class_id(name: str) -> int:
    """A class id that is the same in every scene and run: the simulator's ids for the
    categories it shares with THOR, a stable hash above 1000 for the others."""
    return CLASS_IDS.get(name) or 1000 + zlib.crc32(name.encode()) % 60000


def _class_name(obj_id: str, types: dict[str, str]) -> str:
    if obj_id in types:
        return types[obj_id]
    head = obj_id.split("|")[0].lower()
    return STRUCTURE.get(head, head.capitalize() or "Unknown")


def thor_frame(event, scene: int, video: int, t: int, action: str, ids: dict[str, int]):
    """A contract Frame from a THOR event: RGB, depth (metres), instance ids numbered per scene
    in order of first sight, classes by objectType (walls, floors, ceilings by id prefix)."""
    h, w = event.frame.shape[:2]
    K, pose = from_event_metadata(event.metadata, w, h)
    types = {o["objectId"]: o["objectType"] for o in event.metadata.get("objects", [])}
    colours, inverse = np.unique(event.instance_segmentation_frame.reshape(-1, 3), axis=0, return_inverse=True)
    lut = np.zeros(len(colours), np.uint16)
    instances = {}
    for j, colour in enumerate(colours):
        obj = event.color_to_object_id.get(tuple(int(c) for c in colour))
        if obj is None:
            continue  # an unlabelled colour: void
        iid = ids.setdefault(obj, len(ids) + 1)
        name = _class_name(obj, types)
        instances[str(iid)] = {"class_id": thor_class_id(name), "class_name": name}
        lut[j] = iid
    record = frame_record(scene, video, t, action, K, pose, w, h, dict(sorted(instances.items(), key=lambda kv: int(kv[0]))))
    inst = lut[inverse.ravel()].reshape(h, w)
    return Frame(record, {RGB.name: np.ascontiguousarray(event.frame, np.uint8),
                          DEPTH.name: np.asarray(event.depth_frame, np.float32), INST.name: inst})


def _action_args(action: str, cfg) -> dict:
    if action == "MoveAhead":
        return {"moveMagnitude": cfg.move_step}
    if action in ("RotateLeft", "RotateRight"):
        return {"degrees": cfg.rotate_step}
    return {"degrees": cfg.look_step}


def thor_scene_frames(controller, scene_name: str, scene: int, videos: int, actions: int, cfg, seed: int):
    """Every frame of ``videos`` videos of ``actions`` actions in one THOR scene."""
    controller.reset(scene=scene_name)
    reachable = controller.step(action="GetReachablePositions").metadata["actionReturn"]
    if not reachable:
        raise ValueError(f"{scene_name}: THOR reports no reachable positions")
    space = ReachableSpace([(p["x"], -p["z"]) for p in reachable])
    y = reachable[0]["y"]
    ids: dict[str, int] = {}
    starts = start_states(space, videos, cfg.rotate_step, np.random.default_rng([seed, scene, 1]))
    for video, start in enumerate(starts):
        event = controller.step(action="TeleportFull", x=start.x, y=y, z=-start.z,
                                rotation={"x": 0.0, "y": planner_yaw(start.yaw), "z": 0.0}, horizon=0.0,
                                standing=True)  # planner_yaw is its own inverse
        explorer = Explorer(space, cfg, np.random.default_rng([seed, scene, 2 + video]))
        for t in range(actions):
            action = explorer.act(_agent_state(event.metadata))
            yield thor_frame(event, scene, video, t, action, ids)
            event = controller.step(action=action, **_action_args(action, cfg))


def _thor_scene_job(root: str, make_controller: Callable[[], Any], scene_name: str, scene: int, videos: int,
                    actions: int, cfg, seed: int) -> dict:
    """One scene's shard, on a controller of its own (a job may run in any process or node); its
    source is the THOR scene's name (a pair dataset's split is keyed by it), its videos the
    planner's, numbered."""
    controller = make_controller()
    try:
        frames = thor_scene_frames(controller, scene_name, scene, videos, actions, cfg, seed)
        source = {"name": scene_name, "videos": [f"{scene_name}/{v}" for v in range(videos)]}
        return FrameStore(Path(root)).write_shard(scene, frames, SOURCE_JPEG_QUALITY, lambda: source)
    finally:
        controller.stop()


def collect_thor(make_controller: Callable[[], Any], out, scene_names: list[str], videos: int, actions: int, cfg,
                 seed: int = 0, executor: ExecutorConfig = ExecutorConfig(),
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Collect THOR scenes into a frame dataset, one shard per scene, resumable like collect
    (``out`` locked meanwhile).

    One job per scene runs on ``executor``, each with a controller from ``make_controller()``
    (picklable, for worker processes and Ray tasks). ``progress(done_frames, total_frames)``."""
    generator = {"backend": "ai2thor", "seed": seed, "scenes": scene_names, "videos_per_scene": videos,
                 "actions": actions, "planner": asdict(cfg)}
    jobs = [SceneJob(scene, (make_controller, name, scene, videos, actions, cfg, seed), videos * actions)
            for scene, name in enumerate(scene_names)]
    return write_scenes(out, "nrc-data ingest", generator, _thor_scene_job, jobs, _seen_classes, executor, progress)


def ingest(src, out, options: IngestOptions, executor: ExecutorConfig = ExecutorConfig(),
           progress: Callable[[int, int], None] | None = None) -> dict:
    """``nrc-data ingest SCENES --format ai2thor``: ``src`` names THOR scenes, comma-separated,
    collected live with the planner and the options' videos, actions, resolution, fov and seed."""
    cfg = PlannerConfig()
    scenes = [name.strip() for name in str(src).split(",") if name.strip()]
    make_controller = controller_factory(options.resolution, options.resolution, options.fov, cfg)
    return collect_thor(make_controller, out, scenes, options.videos_per_scene, options.actions, cfg, options.seed,
                        executor, progress)


def _seen_classes(store: FrameStore) -> dict[str, str]:
    """The class table of the scenes written: every class their frames' records name."""
    seen: dict[str, str] = {}
    with FrameReader(store.root) as reader:
        for scene in store.completed_scenes():
            for row in store.read_part(scene)[0].to_pylist():
                for inst in reader.record(row)["instances"].values():
                    seen[str(inst["class_id"])] = inst["class_name"]
    return dict(sorted(seen.items(), key=lambda kv: int(kv[0])))


def controller_factory(width: int, height: int, fov: float, cfg) -> Callable[[], Any]:
    """A picklable maker of AI2-THOR controllers set up for collection; ValueError at once if
    AI2-THOR (the ``thor`` extra) is not installed here."""
    if importlib.util.find_spec("ai2thor") is None:
        raise ValueError(THOR_MISSING)
    return functools.partial(make_controller, width, height, fov, cfg)


def make_controller(width: int, height: int, fov: float, cfg):
    """An AI2-THOR controller set up for collection (needs the ``thor`` extra: ai2thor)."""
    try:
        from ai2thor.controller import Controller
    except ImportError:
        raise ValueError(THOR_MISSING) from None
    return Controller(width=width, height=height, fieldOfView=fov, gridSize=cfg.move_step,
                      rotateStepDegrees=cfg.rotate_step, snapToGrid=False, renderDepthImage=True,
                      renderInstanceSegmentation=True)

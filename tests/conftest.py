"""Shared fixtures: tiny datasets the tests make themselves (no downloads); and the helpers that
tests of several modules share, imported as ``from conftest import ...``."""

from __future__ import annotations

import contextlib
import functools
import ipaddress
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import webdataset as wds

from nrc_data.contract.codecs import decode_png16
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.tar import TarShardWriter
from nrc_data.sim.planner import FreeSpace
from nrc_data.sim.render import BoxRenderer
from nrc_data.sim.scene import make_scene
from nrc_data.sources.collect import CollectConfig, collect
from nrc_data.sources.thor import thor_cam2world, thor_intrinsics

ROOT = Path(__file__).resolve().parents[1]  # the repository: PYTHONPATH for a CLI run in a process of its own
TINY = dict(scenes=3, videos_per_scene=2, actions=12, seed=7, resolution=48)
# The options of nrc-data collect that make the tiny dataset, and of nrc-data shard that make the tiny pairs.
COLLECT_ARGS = ["--scenes", str(TINY["scenes"]), "--videos-per-scene", str(TINY["videos_per_scene"]),
                "--actions", str(TINY["actions"]), "--seed", str(TINY["seed"]), "--resolution", str(TINY["resolution"])]
SHARD_ARGS = ["--window", 5, "--pairs-per-window", 2, "--pairs-per-shard", 10, "--seed", 3,
              "--split", "train=0.34,val=0.33,test=0.33"]
# JSON no reader of the tool may trace back on: (text, what the error line says of it)
PATHOLOGICAL_JSON = {
    "deep": ("[" * 100_000 + "]" * 100_000, "nested too deeply"),  # json's RecursionError
    "bigint": ('{"a": ' + "9" * 5000 + "}", "Exceeds the limit"),  # json's ValueError naming no file
    "utf8": (b"{\"a\": \"\xff\"}", "codec can't decode"),
    "syntax": ("{", "Expecting property name"),
}


def tiny_config(**overrides) -> CollectConfig:
    return CollectConfig(**{**TINY, **overrides})


@functools.cache
def generated_scenes() -> list:
    """Scenes 0..23 of seed 11, made once for the sim tests (layout, objects, furnish)."""
    return [make_scene(11, i) for i in range(24)]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A 3-scene, 72-frame frame dataset at 48 px (read-only: copy it before changing it)."""
    root = tmp_path_factory.mktemp("frames") / "data"
    collect(root, tiny_config())
    return root


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes), to compare datasets byte for byte."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def resign_shard(root: Path, rel: str) -> None:
    """Make the manifest of the frame dataset ``root`` list the sha256 of shard ``rel`` as it
    now is: damage that gets past shard's check of the frame shards (to test what comes after)."""
    import hashlib

    manifest = json.loads((root / "manifest.json").read_text())
    for entry in manifest["shards"]:
        if entry["path"] == rel:
            entry["sha256"] = hashlib.sha256((root / rel).read_bytes()).hexdigest()
    (root / "manifest.json").write_text(json.dumps(manifest))


def write_frames(root: Path, poses, depth=True, size=(32, 24), fov=60.0, K=None, inst=True) -> Path:
    """A hand-made frame dataset of one video: a frame per cam2world in ``poses``, a flat wall
    of depth 2 m (or no depth), random colours, intrinsics ``K`` or those of ``fov``, one
    instance (a Wall) over the whole frame (or, without ``inst``, no instance map: an import
    without labels); for tests with known answers."""
    import numpy as np

    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.contract.writer import FrameStore
    from nrc_data.geometry.camera import intrinsics_from_fov

    w, h = size
    K = np.asarray(intrinsics_from_fov(w, h, fov) if K is None else K, float)
    rng = np.random.default_rng(0)
    store = FrameStore(root)
    store.claim({"backend": "test", "seed": 0, "frames": len(poses), "depth": depth})
    frames = []
    for t, pose in enumerate(poses):
        record = frame_record(0, 0, t, "Test", K, pose, w, h, {"1": {"class_id": 1, "class_name": "Wall"}} if inst else {})
        frames.append(Frame(record, {"rgb": rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                                     "depth": np.full((h, w), 2.0, np.float32) if depth else None,
                                     "inst": np.ones((h, w), np.uint16) if inst else None}))
    store.write_shard(0, frames, jpeg_quality=90)
    store.finalize({"1": "Wall"} if inst else {})
    return root


def write_named_scenes(root: Path, names: list[str], frames: int = 4, size=(32, 24), turning=()) -> Path:
    """A hand-made frame dataset whose scenes have source names, as an import's have (scene i
    named ``names[i]``, one video of ``frames`` frames with depth each, moving 0.1 m a frame, or
    turning in place for the names in ``turning``)."""
    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.contract.writer import FrameStore
    from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading

    w, h = size
    K = intrinsics_from_fov(w, h, 60.0)
    store = FrameStore(root)
    store.claim({"backend": "test", "seed": 0, "scenes": names})
    for scene, name in enumerate(names):
        video = [Frame(frame_record(scene, 0, t, "Imported", K,
                                    pose_from_heading([0.0 if name in turning else 0.1 * t, 1.5, 0.0], 5.0 * t), w, h),
                       {"rgb": np.full((h, w, 3), 40 * t, np.uint8), "depth": np.full((h, w), 2.0, np.float32)})
                 for t in range(frames)]
        store.write_shard(scene, video, 95, lambda name=name: {"name": name, "videos": [name]})
    store.finalize({})
    return root


def look_at_origin(position) -> np.ndarray:
    """(4, 4) OpenCV cam2world of a camera at ``position`` (3,) looking at the world origin,
    its image upright (world +y up; not straight above or below the origin)."""
    forward = -np.asarray(position, float) / np.linalg.norm(position)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, np.cross(forward, right), forward, position
    return pose


def sphere_views(n: int, seed: int = 0, radius: float = 2.0) -> np.ndarray:
    """(n, 4, 4) cameras at random places on a sphere about the origin (latitudes within 60
    degrees), each looking at its centre, in no order: an object capture's views."""
    rng = np.random.default_rng(seed)
    lon, lat = rng.uniform(0, 2 * np.pi, n), np.arcsin(rng.uniform(-np.sin(np.pi / 3), np.sin(np.pi / 3), n))
    centres = radius * np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], 1)
    return np.stack([look_at_origin(c) for c in centres])


def brute_force_nearest(poses, k, max_angle=None, min_baseline=None) -> list[tuple[int, int]]:
    """(source, target) positions into ``poses`` (N, 4, 4): for each target in order, its ``k``
    views by (angle, distance, position), one pose at a time, angles and distances rounded as the
    pair records round them; a reference for the nearest pairing."""
    out = []
    for t, target in enumerate(poses):
        ranked = []
        for s, source in enumerate(poses):
            za, zb = source[:3, 2], target[:3, 2]
            cos = float(za @ zb) / (np.linalg.norm(za) * np.linalg.norm(zb))
            angle = round(math.degrees(math.acos(max(-1.0, min(1.0, cos)))), 4)
            distance = round(float(np.linalg.norm(source[:3, 3] - target[:3, 3])), 5)
            if s == t or (max_angle is not None and angle > max_angle):
                continue
            if min_baseline is None or distance >= min_baseline:
                ranked.append((angle, distance, s))
        out += [(s, t) for *_, s in sorted(ranked)[:k]]
    return out


@pytest.fixture(scope="session")
def tiny_pairs(tiny_dataset, tmp_path_factory) -> Path:
    """Pairs of the tiny dataset: window 5, 2 pairs per window, 10 pairs per shard."""
    from nrc_data.datasets.shard import ShardConfig, shard

    out = tmp_path_factory.mktemp("pairs") / "pairs"
    shard(tiny_dataset, out, ShardConfig(window=5, pairs_per_window=2, pairs_per_shard=10, seed=3,
                                         split=(("train", 0.34), ("val", 0.33), ("test", 0.33))))
    return out


NORMALS = dict(scenes=1, videos_per_scene=2, actions=10, seed=5, resolution=64,
               fields=("rgb", "depth", "inst", "normal"))  # a frame dataset with surface normals


@pytest.fixture(scope="session")
def normal_dataset(tmp_path_factory) -> Path:
    """One scene of 20 frames at 64 px with every field, surface normals too (read-only)."""
    root = tmp_path_factory.mktemp("normals") / "data"
    collect(root, CollectConfig(**NORMALS))
    return root


@pytest.fixture(scope="session")
def normal_pairs(normal_dataset, tmp_path_factory) -> Path:
    """Pairs of ``normal_dataset``, every field copied: window 5, 2 pairs per window, all in train."""
    from nrc_data.datasets.shard import ShardConfig, shard

    out = tmp_path_factory.mktemp("normal_pairs") / "pairs"
    shard(normal_dataset, out, ShardConfig(window=5, pairs_per_window=2, pairs_per_shard=10, seed=3,
                                           split=(("train", 1.0),)))
    return out


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_pairs, tmp_path_factory) -> Path:
    """A tiny-preset checkpoint after a few steps on the tiny pairs."""
    from nrc_model.configs import resolve_config
    from nrc_model.train import train

    run = tmp_path_factory.mktemp("run") / "run"
    train(resolve_config({"shards": str(tiny_pairs), "out": str(run), "steps": 3, "workers": 0}, None))
    return run / "checkpoints" / "last.pt"


@pytest.fixture
def exported(tiny_dataset, tmp_path):
    """Video 0 of scene 1 of the tiny dataset, exported by nrc-data export as transforms.json (a
    copy of its own for each test)."""
    from click.testing import CliRunner

    from cli.data import main

    result = CliRunner().invoke(main, ["export", str(tiny_dataset), "--format", "transforms-json", "--out",
                                       str(tmp_path / "tj"), "--scene", "1", "--video", "0"])
    assert result.exit_code == 0, result.output
    return tmp_path / "tj"


# torchvision's resnet34 (He et al. 2016, as torchvision builds it): (channels, blocks, stride)
# of layer1..4; the first block of a layer that changes shape has a downsample (1x1 conv, BN).
RESNET34_LAYERS = ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2))


def resnet34_state_dict(width: int = 64, seed: int = 0) -> dict:
    """Random tensors under the keys and shapes of torchvision's ``resnet34().state_dict()``
    (with layer4 and fc, which the encoder ignores); ``width`` scales every layer's channels."""
    import torch

    g = torch.Generator().manual_seed(seed)
    sd = {}

    def conv(name, cout, cin, k):
        sd[f"{name}.weight"] = torch.randn(cout, cin, k, k, generator=g) * (2 / (cin * k * k)) ** 0.5

    def bn(name, c):
        sd[f"{name}.weight"] = 1 + 0.1 * torch.randn(c, generator=g)
        sd[f"{name}.bias"] = 0.1 * torch.randn(c, generator=g)
        sd[f"{name}.running_mean"] = 0.1 * torch.randn(c, generator=g)
        sd[f"{name}.running_var"] = 0.5 + torch.rand(c, generator=g)
        sd[f"{name}.num_batches_tracked"] = torch.tensor(12345)

    conv("conv1", width, 3, 7)
    bn("bn1", width)
    cin = width
    for i, (channels, blocks, stride) in enumerate(RESNET34_LAYERS, start=1):
        cout = channels * width // 64
        for b in range(blocks):
            p = f"layer{i}.{b}"
            conv(f"{p}.conv1", cout, cin, 3)
            bn(f"{p}.bn1", cout)
            conv(f"{p}.conv2", cout, cout, 3)
            bn(f"{p}.bn2", cout)
            if b == 0 and (stride != 1 or cin != cout):
                conv(f"{p}.downsample.0", cout, cin, 1)
                bn(f"{p}.downsample.1", cout)
            cin = cout
    sd["fc.weight"] = 0.01 * torch.randn(1000, cin, generator=g)
    sd["fc.bias"] = torch.zeros(1000)
    return sd


def edit_manifest(root, path, value):
    """Set the field at ``path`` (keys) of the manifest of ``root`` to ``value``."""
    manifest = json.loads((root / "manifest.json").read_text())
    node = manifest
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    (root / "manifest.json").write_text(json.dumps(manifest))


def read_field(root: Path, row: dict, field: str) -> bytes:
    """One field of the frame of index ``row`` of ``root``, as stored (its shard opened and
    closed: the library reads many through one FrameReader)."""
    with FrameReader(root) as reader:
        return reader.read(row, field)


def load_frame(root, row):
    """(record, depth in metres, instance ids) of the frame of index ``row`` of ``root``."""
    record = json.loads(read_field(root, row, "json"))
    depth = decode_png16(read_field(root, row, "depth")).astype(np.float64) * record["depth_scale"]
    inst = decode_png16(read_field(root, row, "inst"))
    return record, depth, inst


def pair_samples(root, split):
    """Every sample of the pair dataset's ``split``, in shard order."""
    out = []
    for tar in sorted((root / split).glob("*.tar")):
        out += list(wds.WebDataset(str(tar), shardshuffle=False))
    return out


# --- pair shards made by hand, for the loader's tests ------------------------------------------

def all_records(pairs_root, split="train"):
    """Every sample of the pair dataset's ``split``, by key."""
    out = {}
    for tar in sorted((pairs_root / split).glob("*.tar")):
        for s in wds.WebDataset(str(tar), shardshuffle=False):
            out[s["__key__"]] = s
    return out


def write_pair_shard(path, samples, edit=lambda key, name, data: data):
    """A pair shard of ``samples`` (webdataset dicts), each member's bytes through ``edit``;
    members ``edit`` returns None for are left out."""
    with open(path, "wb") as f:
        writer = TarShardWriter(f)
        for s in samples:
            for name in sorted(k for k in s if not k.startswith("__")):
                data = edit(s["__key__"], name, s[name])
                if data is not None:
                    writer.add(f"{s['__key__']}.{name}", data)
        writer.close()
    return str(path)


def first_shard_samples(pairs_root):
    """The samples of the pair dataset's first train shard, in order."""
    return list(wds.WebDataset(str(sorted((pairs_root / "train").glob("*.tar"))[0]), shardshuffle=False))


def write_layout(tmp_path, samples, sizes):
    """Consecutive runs of ``samples`` as shards of ``sizes`` (plain tars, no manifest)."""
    bounds = np.cumsum([0, *sizes])
    return [write_pair_shard(tmp_path / f"part-{i}.tar", samples[a:b])
            for i, (a, b) in enumerate(zip(bounds, bounds[1:]))]


def zero_tail(data):  # a JPEG that no longer decodes
    return data[:40] + b"\x00" * (len(data) - 40)


# --- a THOR stand-in -----------------------------------------------------------------------------

class FakeController:
    """THOR's controller API over a procedural scene: the world is THOR's (left-handed), i.e.
    our scene with z flipped; rotation.y turns right; horizon positive looks down."""

    def __init__(self, size=48, fov=90.0):
        self.size, self.fov = size, fov

    def reset(self, scene):
        self.scene = make_scene(9, int(scene.removeprefix("Fake")))
        self.free = FreeSpace(self.scene, 0.2)
        self.renderer = BoxRenderer(self.scene, thor_intrinsics(self.fov, self.size, self.size), self.size, self.size)
        self.agent = {"x": 0.0, "y": 0.9, "z": 0.0, "yaw": 0.0, "horizon": 0.0}
        return self._event(True)

    def step(self, action, **kw):
        a = self.agent
        ok = True
        if action == "GetReachablePositions":
            cells = np.argwhere(self.free.coarse)
            positions = [{"x": (i + 0.5) * 0.25, "y": 0.9, "z": -(k + 0.5) * 0.25} for i, k in cells]
            return self._event(True, positions)
        if action == "TeleportFull":
            a.update(x=kw["x"], z=kw["z"], yaw=kw["rotation"]["y"], horizon=kw["horizon"])
        elif action == "MoveAhead":
            t = math.radians(a["yaw"])
            x, z = a["x"] + kw["moveMagnitude"] * math.sin(t), a["z"] + kw["moveMagnitude"] * math.cos(t)
            ok = self.free.segment_clear(a["x"], -a["z"], x, -z)
            if ok:
                a.update(x=x, z=z)
        elif action in ("RotateLeft", "RotateRight"):
            a["yaw"] = (a["yaw"] + (kw["degrees"] if action == "RotateRight" else -kw["degrees"])) % 360
        elif action in ("LookUp", "LookDown"):
            a["horizon"] += kw["degrees"] if action == "LookDown" else -kw["degrees"]
        return self._event(ok)

    def _event(self, ok, ret=None):
        a = self.agent
        camera = {"x": a["x"], "y": 1.5, "z": a["z"]}
        out = self.renderer.render(thor_cam2world(camera, a["yaw"], a["horizon"]))
        ids = np.unique(out.instance)
        colours = {int(i): (int(i) * 37 % 256, int(i) * 91 % 256, int(i) // 7 % 256) for i in ids if i}
        seg = np.zeros((self.size, self.size, 3), np.uint8)
        for i, c in colours.items():
            seg[out.instance == i] = c
        names = self.scene.instance_class
        object_id = {c: f"{names[i]}|{i}" for i, c in colours.items()}
        objects = [{"objectId": f"{names[i]}|{i}", "objectType": names[i]} for i in colours if names[i] != "Wall"]
        metadata = {"agent": {"position": {"x": a["x"], "y": 0.9, "z": a["z"]}, "rotation": {"x": 0, "y": a["yaw"], "z": 0},
                              "cameraHorizon": a["horizon"]},
                    "cameraPosition": camera, "fov": self.fov, "objects": objects, "lastActionSuccess": ok,
                    "actionReturn": ret}
        return SimpleNamespace(frame=out.rgb, depth_frame=out.depth, instance_segmentation_frame=seg,
                               color_to_object_id=object_id, metadata=metadata)

    @property
    def last_event(self):
        return self._event(True)

    def stop(self):
        self.scene = None


# --- processes -----------------------------------------------------------------------------------

_HOLD = ("import sys, time; from nrc_data.run.lock import output_lock\n"
         "with output_lock(sys.argv[1], 'nrc-data collect'):\n"
         "    print('held', flush=True); time.sleep(60)\n")


def lock_holder(root):
    """A process of its own holding the output lock of ``root`` (as nrc-data collect) for 60 s."""
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(root)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def wait_until(condition, seconds: float) -> None:
    """Wait up to ``seconds`` for ``condition()``, then assert it."""
    deadline = time.time() + seconds
    while not condition() and time.time() < deadline:
        time.sleep(0.1)
    assert condition()


def child_pids(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def descendants(pid: int) -> dict[int, str]:
    """Every process below ``pid`` (children, theirs, ...), by pid, with its name."""
    parents, names = {}, {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name, rest = text.split(" (", 1)[1].rsplit(")", 1)
        parents[int(stat.parent.name)], names[int(stat.parent.name)] = int(rest.split()[1]), name
    found, todo = {}, [pid]
    while todo:
        parent = todo.pop()
        for child in [p for p, pp in parents.items() if pp == parent]:
            found[child] = names[child]
            todo.append(child)
    return found


def inet_sockets(pids) -> list[tuple[str, str, ipaddress.IPv4Address | ipaddress.IPv6Address,
                                          ipaddress.IPv4Address | ipaddress.IPv6Address]]:
    """The TCP and UDP sockets (IPv4 and IPv6) that the processes ``pids`` hold open now, each as
    (process name, protocol, local address, peer address); a peer 0.0.0.0 or :: is none (a
    listener, an unconnected UDP socket). IPv4 in IPv6 (::ffff:127.0.0.1) is given as IPv4.
    Read from /proc: each process's socket inodes, found in /proc/net/{tcp,udp}{,6}."""
    owners = {}
    for pid in pids:
        with contextlib.suppress(OSError):  # a process that ends meanwhile
            name = Path(f"/proc/{pid}/comm").read_text().strip()
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                with contextlib.suppress(OSError):
                    link = os.readlink(fd)
                    if link.startswith("socket:["):
                        owners[link[8:-1]] = name
    found = []
    for protocol in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{protocol}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in owners:
                found.append((owners[fields[9]], protocol, _proc_net_address(fields[1]), _proc_net_address(fields[2])))
    return found


def _proc_net_address(field: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """The address of a /proc/net/tcp field ``HEX:PORT``: 32-bit words in host (little-endian) order."""
    hex_address = field.split(":")[0]
    packed = b"".join(bytes.fromhex(hex_address[i:i + 8])[::-1] for i in range(0, len(hex_address), 8))
    address = ipaddress.ip_address(packed)
    return getattr(address, "ipv4_mapped", None) or address


def is_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie does not)."""
    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as f:  # a zombie is dead
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (ProcessLookupError, FileNotFoundError):  # gone, also between the two looks
        return False


# A CLI run, in a process of its own, that waits at ``module.name`` (a function, or a class's
# method as ``Class.method``) from its ``calls``-th call on until a gate file exists: a run caught
# mid-way (holding its --out) at a known point, for tests of two runs at once and of signals. It
# takes Ctrl-C as Python's default handler does, whatever the disposition it inherited (a job
# started in the background by a non-interactive shell inherits SIGINT ignored).
_PAUSED_RUN = """
import functools, importlib, pathlib, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
module, name, calls, gate = sys.argv[1:5]
owner = importlib.import_module(module)
*path, name = name.split(".")
for part in path:
    owner = getattr(owner, part)
original, seen = getattr(owner, name), [0]
@functools.wraps(original)
def paused(*args, **kwargs):
    seen[0] += 1
    if seen[0] >= int(calls):
        pathlib.Path(gate + ".reached").touch()
        while not pathlib.Path(gate).exists():
            time.sleep(0.01)
    return original(*args, **kwargs)
setattr(owner, name, paused)
from cli.data import main
main(sys.argv[5:], prog_name="nrc-data")
"""


def start_paused_run(pause_at: str, gate: Path, *args, calls: int = 1):
    """Start ``nrc-data ARGS`` in a subprocess that waits at ``pause_at`` ("module:function" or
    "module:Class.method"), from its ``calls``-th call on, until the file ``gate`` exists;
    return it once it waits there (it has said so: a signal sent now lands there)."""
    module, name = pause_at.split(":")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", _PAUSED_RUN, module, name, str(calls), str(gate), *map(str, args)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reached = Path(f"{gate}.reached")
    deadline = time.time() + 600  # against a hang only: a slow machine just takes longer to get there
    while not reached.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None and reached.exists(), proc.communicate()
    return proc


def refused_while_another_runs(run, pause_at: str, gate: Path, first: list, second: list) -> str:
    """Start ``nrc-data FIRST`` paused at ``pause_at`` (holding its --out), run ``SECOND`` with
    ``run`` meanwhile, then let the first finish; return the second's output line. The second
    must fail with one line and exit status 2, the first succeed."""
    proc = start_paused_run(pause_at, gate, *first)
    try:
        result = run(*second)
        lines = result.output.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1, result.output
    finally:
        gate.touch()
        _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return lines[0]


@pytest.fixture(scope="session")
def ray_cluster() -> str:
    """A local Ray of 2 CPUs on 127.0.0.1 for the whole session, started as a run starts its own
    (ray_head.local_ray), with this process as a driver (the library's Ray runs in this process
    reuse it); its address, for a test's own CLI process to connect to as another driver."""
    import logging

    ray = pytest.importorskip("ray")
    from nrc_data.run.ray_head import local_ray

    # Workers import what the tests hand them by reference: the job functions of executor_jobs.py
    # (beside the executor's tests) and this module's FakeController. The head (and so every Ray
    # process) inherits this PYTHONPATH; the tests' own processes do not.
    here = Path(__file__).parent
    with contextlib.ExitStack() as stack:
        with pytest.MonkeyPatch.context() as env:
            env.setenv("PYTHONPATH", os.pathsep.join([str(here), str(here / "nrc_data" / "run")]), prepend=os.pathsep)
            address = stack.enter_context(local_ray(cpus=2))
        stack.callback(ray.shutdown)
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        yield address


HAND_MADE_CLASSES = {"1": {"class_id": 1, "class_name": "Wall"}, "2": {"class_id": 2, "class_name": "Floor"},
                     "3": {"class_id": 5, "class_name": "Sofa"}, "4": {"class_id": 4, "class_name": "Bed"}}


def hand_made():
    """A 4x8 frame with known answers: wall, floor, sofa and bed in vertical bands at depths
    1, 2, 3, 4 m (instances 1..4, classes HAND_MADE_CLASSES)."""
    import numpy as np

    from nrc_data.contract.records import Frame

    inst = np.repeat(np.array([[1, 1, 2, 2, 3, 3, 4, 4]], np.uint16), 4, 0)
    depth = inst.astype(np.float32)
    return Frame({"instances": HAND_MADE_CLASSES}, {"rgb": np.zeros((4, 8, 3), np.uint8), "depth": depth, "inst": inst}, "k")


# --- rendered captures with known cameras, for the pose check ------------------------------------

def object_capture(views: int = 10, size: int = 256, scene: int = 0) -> list:
    """An object capture rendered by the simulator: ``views`` Frames (rgb, depth, records of
    scene ``scene``, video 0) on an arc of 1.6 rad, 1.6 m round a bed of scene 0 of seed 7, 1.2 m
    above it, each looking at it (pitched down: a transposed rotation is another rotation)."""
    from capture_writers import look_at

    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.geometry.camera import intrinsics_from_fov

    world = make_scene(7, 0)
    x0, z0, x1, z1 = world.footprints[0]
    centre = np.array([(x0 + x1) / 2, 0.4, (z0 + z1) / 2])
    K = intrinsics_from_fov(size, size, 70.0)
    renderer = BoxRenderer(world, K, size, size)
    frames = []
    for t, angle in enumerate(np.linspace(-0.3, 1.3, views)):
        pose = look_at(centre + [1.6 * np.sin(angle), 1.2, 1.6 * np.cos(angle)], centre, up=(0.0, 1.0, 0.0))
        out = renderer.render(pose)
        frames.append(Frame(frame_record(scene, 0, t, "Imported", K, pose, size, size), {"rgb": out.rgb, "depth": out.depth}))
    return frames


def write_scenes(root: Path, scenes: dict, edits: dict | None = None, depth: bool = True) -> Path:
    """A frame dataset of ``scenes`` ({scene: [Frame]}, each Frame's record of that scene), each
    frame's record first changed by ``edits[(scene, t)]`` (a function of the record) where
    given; without ``depth``, the frames' depth left out (an import of images alone); no labels."""
    import copy

    from nrc_data.contract.records import Frame
    from nrc_data.contract.writer import FrameStore

    store = FrameStore(root)
    store.claim({"backend": "test", "seed": 0})
    for scene, frames in scenes.items():
        written = []
        for f in frames:
            record = {**copy.deepcopy(f.record), "instances": {}}  # no labels
            (edits or {}).get((scene, record["t"]), lambda r: None)(record)
            written.append(Frame(record, {"rgb": f.rgb, "depth": f.depth if depth else None}))
        store.write_shard(scene, written, 90)
    store.finalize({})
    return root

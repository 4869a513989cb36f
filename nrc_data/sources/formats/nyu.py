"""NYU Depth v2, labelled (``--format nyu``): the official ``nyu_depth_v2_labeled.mat``, every frame
in one MATLAB v7.3 file (HDF5, read with h5py: the ``nyu`` extra), each image a frame without a
pose (schema 3).

The file as h5py sees it holds MATLAB's arrays transposed (MATLAB is column-major): ``images``
(N, 3, W, H) uint8, ``depths`` (N, W, H) float metres, ``labels`` (N, W, H) class numbers into
``names`` (0 = unlabelled), ``instances`` (N, W, H) instance numbers within a class, ``names``
(1, C) and ``scenes`` (1, N) references to MATLAB strings. An instance is a (label, instance)
pair, as the official toolbox's get_instance_masks.m builds them: ids 1.. in the sorted order of
the pairs present (MATLAB's unique rows), label 0 void. Each class keeps its name (its id is its
label); a class map (``class_map``: the common classMapping40.mat, or a JSON object from names
to group names) groups them. ``splits`` (the official splits.mat, MATLAB v5, its 1-based
testNdxs) keeps the 654 test images alone. The scenes are NYU's (``scenes``: kitchen_0004, ...),
in their first image's order, a video each, its frames in the file's order; each frame's
``source`` says its image number in the file (1-based, as splits.mat counts).
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from nrc_data.contract.codecs import SOURCE_JPEG_QUALITY
from nrc_data.contract.fields import MAX_FRAMES_PER_VIDEO
from nrc_data.contract.writer import FrameStore
from nrc_data.run.executor import ExecutorConfig
from nrc_data.run.fileio import read_json
from nrc_data.sources.driver import SceneJob, write_scenes
from nrc_data.sources.imports import (ImportReport, IngestError, IngestOptions, SourceFrame, scaled_intrinsics,
                                      to_frames)

from .plan import merged_report

OPTIONS = ("resize", "splits", "class_map")  # the IngestOptions it reads
DATASETS = ("images", "depths", "labels", "instances", "names")  # what the file must hold
SPLITS = {"test": "testNdxs", "train": "trainNdxs"}  # splits.mat's 1-based image numbers per split

# NYU's published colour camera (the toolbox's camera_params.m, 640 x 480), whose principal point
# is in MATLAB's 1-based pixel coordinates (pixel 1's centre at 1): the contract's (pixel 0's
# centre at 0.5) is half a pixel less.
FX, FY, CX, CY = 518.857901, 519.469611, 325.582449, 253.736166
NYU_SIZE = (640, 480)
K_NYU = np.array([[FX, 0.0, CX - 0.5], [0.0, FY, CY - 0.5], [0.0, 0.0, 1.0]])


def source_of(file: Path, number: int) -> str:
    """A frame's ``source``: its image ``number`` (1-based) in the file: ``nyu_depth_v2_labeled.mat#1``."""
    return f"{Path(file).name}#{number}"


def image_number(source: str) -> int | None:
    """The 1-based image number a frame's ``source_of`` names; None for another source."""
    match = re.fullmatch(r".+\.mat#([1-9][0-9]*)", source or "")
    return None if match is None else int(match.group(1))


# --- the files -------------------------------------------------------------------------------

def _h5py():
    try:
        import h5py
    except ImportError:
        raise IngestError("--format nyu reads MATLAB v7.3 files with h5py: pip install 'nrc[nyu]'") from None
    return h5py


def _loadmat(path: Path) -> dict:
    """A MATLAB v5 file's variables (scipy.io.loadmat); IngestError naming the file otherwise."""
    try:
        from scipy.io import loadmat
    except ImportError:
        raise IngestError(f"{path}: MATLAB v5 files are read with scipy: pip install 'nrc[nyu]'") from None
    try:
        return loadmat(path)
    except (ValueError, TypeError, OSError, NotImplementedError) as e:
        raise IngestError(f"{path}: not a MATLAB v5 file ({e})") from None


def open_labeled(path: Path):
    """The file, open (h5py.File), its datasets checked; IngestError naming the file otherwise."""
    h5py, path = _h5py(), Path(path)
    if not path.is_file():
        raise IngestError(f"{path}: no such file (--format nyu reads nyu_depth_v2_labeled.mat)")
    if not h5py.is_hdf5(path):
        raise IngestError(f"{path}: not an HDF5 file (MATLAB v7.3), as nyu_depth_v2_labeled.mat is")
    f = h5py.File(path, "r")
    try:
        _check_layout(path, f)
    except IngestError:
        f.close()
        raise
    return f


def _check_layout(path: Path, f) -> None:
    missing = [name for name in DATASETS if name not in f]
    if missing:
        raise IngestError(f"{path}: no dataset {', '.join(missing)} (nyu_depth_v2_labeled.mat holds "
                          f"{', '.join(DATASETS)})")
    images = f["images"]
    if images.ndim != 4 or images.shape[1] != 3 or images.dtype != np.uint8:
        raise IngestError(f"{path}: images is {images.dtype} {images.shape}, expected uint8 (N, 3, W, H) "
                          "(MATLAB's H x W x 3 x N, as h5py reads it)")
    n, _, w, h = images.shape
    for name in ("depths", "labels", "instances"):
        if f[name].shape != (n, w, h):
            raise IngestError(f"{path}: {name} is {f[name].shape}, expected (N, W, H) = {(n, w, h)} as images'")
    if "scenes" in f and f["scenes"].size != n:
        raise IngestError(f"{path}: scenes names {f['scenes'].size} images, images holds {n}")


def _string(f, ref) -> str:
    """A MATLAB string (a char array behind a reference) as text."""
    return "".join(map(chr, np.asarray(f[ref][()]).ravel()))


def _strings(f, path: Path, name: str) -> list[str]:
    """A MATLAB cell of strings (``names``, ``scenes``) as text; IngestError naming the file."""
    try:
        return [_string(f, ref) for ref in np.asarray(f[name]).ravel()]
    except (TypeError, ValueError, KeyError) as e:
        raise IngestError(f"{path}: {name} is not a MATLAB cell of strings ({e})") from None


def class_names(f, path: Path) -> list[str]:
    """The file's class names, label 1 first."""
    return _strings(f, path, "names")


def scene_of_each(f, path: Path) -> list[str]:
    """Each image's scene name (one scene, the file's stem, without ``scenes``)."""
    if "scenes" not in f:
        return [path.stem] * f["images"].shape[0]
    return _strings(f, path, "scenes")


def split_numbers(path: Path, split: str = "test") -> list[int]:
    """The 1-based image numbers of ``split`` in the official splits.mat (MATLAB v5, read with
    scipy); IngestError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise IngestError(f"{path}: no such file (splits.mat, with NYU's testNdxs)")
    mat = _loadmat(path)
    key = SPLITS[split]
    if key not in mat:
        raise IngestError(f"{path}: no {key} (splits.mat holds testNdxs and trainNdxs)")
    numbers = np.asarray(mat[key]).ravel()
    if not np.issubdtype(numbers.dtype, np.number) or (numbers < 1).any() or (numbers != np.round(numbers)).any():
        raise IngestError(f"{path}: {key} must hold image numbers from 1")
    return sorted(int(v) for v in numbers)


def read_class_map(path: Path, names: list[str]) -> tuple[dict[str, str], list[str]]:
    """(name -> group, groups in id order) of a class map: classMapping40.mat (allClassName,
    className, 1-based mapClass; groups in its className order) or a JSON object {name: group}
    (groups sorted; a name it leaves out stays a class of its own). IngestError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise IngestError(f"{path}: no such file (a class map: classMapping40.mat or a JSON object)")
    if path.suffix.lower() == ".json":
        try:
            mapping = read_json(path, "class map (JSON)")
        except ValueError as e:
            raise IngestError(str(e)) from None
        if not isinstance(mapping, dict) or not all(isinstance(v, str) and v for v in mapping.values()):
            raise IngestError(f"{path}: a class map is a JSON object from class names to group names")
        grouped = {name: mapping.get(name, name) for name in names}
        return grouped, sorted(set(grouped.values()))
    return _class_map_mat(path, names)


def _class_map_mat(path: Path, names: list[str]) -> tuple[dict[str, str], list[str]]:
    try:
        mat = _loadmat(path)
        every = [str(np.asarray(v).ravel()[0]) for v in np.asarray(mat["allClassName"]).ravel()]
        groups = [str(np.asarray(v).ravel()[0]) for v in np.asarray(mat["className"]).ravel()]
        to_group = np.asarray(mat["mapClass"]).ravel().astype(int)
    except (IngestError, KeyError, IndexError) as e:
        raise IngestError(f"{path}: not a class map as classMapping40.mat is (allClassName, className, mapClass: "
                          f"{e})") from None
    if len(to_group) != len(every) or not ((1 <= to_group) & (to_group <= len(groups))).all():
        raise IngestError(f"{path}: mapClass must give each of its {len(every)} names a group of 1..{len(groups)}")
    mapping = {name: groups[g - 1] for name, g in zip(every, to_group)}
    unmapped = [name for name in names if name not in mapping]
    if unmapped:
        raise IngestError(f"{path}: maps no group to {len(unmapped)} of the file's class names (first: "
                          f"{', '.join(unmapped[:3])})")
    return {name: mapping[name] for name in names}, groups


# --- the plan --------------------------------------------------------------------------------

@dataclass
class NyuPlan:
    """What every scene's job needs: the file, each scene's name and image numbers, each
    label's class (id, name: the record's), and the class table."""

    path: str
    scenes: list[tuple[str, list[int]]]  # (name, 1-based image numbers in file order)
    label_classes: list[tuple[int, str]]  # label - 1 -> (class id, class name)
    classes: dict[str, str]  # class id -> name, the manifest's


def plan_nyu(path: Path, options: IngestOptions) -> NyuPlan:
    path = Path(path)
    with open_labeled(path) as f:
        names = class_names(f, path)
        scene_names = scene_of_each(f, path)
    numbers = list(range(1, len(scene_names) + 1))
    if options.splits is not None:
        test = split_numbers(options.splits)
        past = [n for n in test if n > len(numbers)]
        if past:
            raise IngestError(f"{options.splits}: testNdxs names image {past[0]}, {path} holds {len(numbers)}")
        numbers = test
    scenes: dict[str, list[int]] = {}
    for n in numbers:
        scenes.setdefault(scene_names[n - 1], []).append(n)
    if any(len(v) > MAX_FRAMES_PER_VIDEO for v in scenes.values()):
        raise IngestError(f"{path}: a scene holds more than {MAX_FRAMES_PER_VIDEO} images")
    if options.class_map is None:
        label_classes = [(i + 1, name) for i, name in enumerate(names)]
        classes = {str(i + 1): name for i, name in enumerate(names)}
    else:
        grouped, groups = read_class_map(options.class_map, names)
        ids = {group: i + 1 for i, group in enumerate(groups)}
        label_classes = [(ids[grouped[name]], grouped[name]) for name in names]
        classes = {str(i): group for group, i in ids.items()}
    return NyuPlan(str(path), list(scenes.items()), label_classes, classes)


def instance_map(labels: np.ndarray, instances: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """((H, W) uint16 instance ids, each id's label) of a frame's (H, W) labels and instance
    numbers, as get_instance_masks.m makes them: an instance per (label, instance) pair present,
    ids 1.. in the pairs' sorted order (MATLAB's unique rows), label 0 void. The pairs are
    counted by one bincount of label * base + instance, not sorted (benchmarks/nyu_import.py)."""
    base = int(instances.max(initial=0)) + 1
    pairs = labels.astype(np.int64) * base + instances
    counts = np.bincount(pairs.ravel(), minlength=base)
    present = np.flatnonzero(counts[base:]) + base  # the labelled pairs, in sorted order
    if len(present) > 65535:
        raise ValueError(f"{len(present)} instances, more than a 16-bit instance map holds")
    lookup = np.zeros(len(counts), np.uint16)
    lookup[present] = np.arange(1, len(present) + 1)
    return lookup[pairs], (present // base).tolist()


def read_frame(f, plan: NyuPlan, number: int) -> SourceFrame:
    """Image ``number`` (1-based) of the open file as a frame without a pose."""
    i, where = number - 1, f"{plan.path}: image {number}"
    rgb = np.ascontiguousarray(f["images"][i].transpose(2, 1, 0))  # (3, W, H) -> (H, W, 3)
    depth = np.ascontiguousarray(f["depths"][i].T).astype(np.float32)
    labels, numbers = f["labels"][i].T, f["instances"][i].T
    if labels.size and int(labels.max()) > len(plan.label_classes):
        raise IngestError(f"{where}: label {int(labels.max())} past the file's {len(plan.label_classes)} names")
    try:
        inst, labels_of = instance_map(labels, numbers)
    except ValueError as e:
        raise IngestError(f"{where}: {e}") from None
    instances = {str(k + 1): {"class_id": plan.label_classes[label - 1][0],
                              "class_name": plan.label_classes[label - 1][1]} for k, label in enumerate(labels_of)}
    h, w = rgb.shape[:2]
    K = scaled_intrinsics(K_NYU, w / NYU_SIZE[0], h / NYU_SIZE[1])  # another size: the same camera's grid
    return SourceFrame(where, rgb, depth, K, None, inst, instances, source_of(Path(plan.path), number))


def write_nyu_scene(root: str, scene: int, plan: NyuPlan, options: IngestOptions) -> dict:
    """One scene's job: its images as one video of unposed frames, written as its shard."""
    name, numbers = plan.scenes[scene]
    report = ImportReport()
    report.note("NYU Depth v2 images have no pose: imported as frames without one (schema 3); segment, "
                "depth-order and codebook evaluate them, shard does not pair them")
    with open_labeled(Path(plan.path)) as f:
        sources = (read_frame(f, plan, n) for n in numbers)
        entry = FrameStore(Path(root)).write_shard(
            scene, to_frames(sources, scene, 0, options.resize, report), SOURCE_JPEG_QUALITY,
            lambda: {"name": name, "videos": [name], "dropped": report.dropped(),
                     "report": json.loads(json.dumps(report.to_dict()))})
    return entry


def ingest(src: Path, out: Path, options: IngestOptions, executor: ExecutorConfig = ExecutorConfig(),
           progress: Callable[[int, int], None] | None = None) -> tuple[dict, ImportReport]:
    """``nrc-data ingest nyu_depth_v2_labeled.mat --format nyu``: every image (or splits.mat's
    test images) as a frame without a pose, a scene per NYU scene, one job each; return the
    manifest and the import's report."""
    plan = plan_nyu(Path(src), options)
    generator = {"backend": "nyu", "seed": 0, "source": str(src), "scenes": [name for name, _ in plan.scenes],
                 "frames": sum(len(numbers) for _, numbers in plan.scenes), "file_bytes": Path(src).stat().st_size,
                 **{k: (None if v is None else list(v) if isinstance(v, tuple) else str(v))
                    for k, v in asdict(options).items() if k in OPTIONS}}
    jobs = [SceneJob(i, (i, plan, options), len(numbers)) for i, (_, numbers) in enumerate(plan.scenes)]
    manifest = write_scenes(out, "nrc-data ingest", generator, write_nyu_scene, jobs, plan.classes, executor, progress)
    report = merged_report(Path(out))
    if options.splits is not None:
        report.note(f"kept the {manifest['counts']['frames']} test images of {options.splits} (testNdxs)")
    return manifest, report

"""Frame order where names are not zero-padded (0.png ... 10.png ... 12.png): natural order
against independent references, and every importer end to end, each frame's K and cam2world
against the camera the test wrote for its file, video frame t in the order of the number in
the name."""

from __future__ import annotations

import random
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

import capture_writers as fixtures
from capture_writers import expect_error, import_shard_verify

from nrc_data.sources.formats.order import in_camera_order, natural_key

N = 13  # frames 0..12: sorted order 0, 1, 10, 11, 12, 2, ... is not natural order
POSES = fixtures.orbit_poses(N, centre=(0.3, -0.2, 1.1), radius=3.0, seed=5)
SIZE = (32, 24)
K = np.array([[30.0, 0, 16.25], [0, 31.0, 12.5], [0, 0, 1]])  # contract pixels


def number(name: str) -> int:
    """The frame number a test file's name holds (its only digit run)."""
    (digits,) = re.findall(r"\d+", name)
    return int(digits)


def unpadded(pattern: str, order: str = "natural") -> list[str]:
    """The N frames' names (``pattern`` with {} for the number) in ``order``."""
    names = [pattern.format(i) for i in range(N)]
    return names if order == "natural" else sorted(names)


# --- natural order -----------------------------------------------------------------------------

def test_natural_order_is_the_order_of_the_number_in_the_name():
    rng = random.Random(0)
    numbers = rng.sample(range(100000), 200)
    names = [f"r_{n}.png" for n in numbers]
    assert sorted(names, key=natural_key) == [f"r_{n}.png" for n in sorted(numbers)]


def test_natural_order_is_sorted_order_of_the_names_zero_padded():
    """The reference pads every digit run to one width with a regex and sorts as text; names
    mix letters, digits and punctuation that sorts before and after digits ('.', '_')."""
    rng = random.Random(1)
    names = sorted({"".join(rng.choice("ab._-/0123456789") for _ in range(rng.randint(1, 8))) for _ in range(3000)})

    def padded(name):
        return re.sub(r"[0-9]+", lambda m: m.group().zfill(12), name), name

    assert sorted(names, key=natural_key) == sorted(names, key=padded)


def test_zero_padded_names_sort_the_same_in_both_orders():
    rng = random.Random(2)
    names = [f"{rng.choice(['IMG_', 'img_', 'frame-', 'a.', 'cam1/'])}{rng.randrange(10**6):06d}."
             f"{rng.choice(['png', 'JPG'])}" for _ in range(500)]
    assert sorted(names, key=natural_key) == sorted(names)


def test_the_refusal_names_two_files_that_swap(tmp_path):
    files = [tmp_path / "image" / f"{i}.png" for i in range(49)]
    expect_error(lambda: in_camera_order(files, tmp_path, None, "the cameras are matched to the images", "its tools"),
                 f"{tmp_path}: image/10.png comes before image/2.png in sorted order but after it in natural order, "
                 "and the cameras are matched to the images by position; pass `frame_order` natural",
                 "or `frame_order` sorted (as its tools list them)")
    assert in_camera_order(files, tmp_path, "natural", "", "") == files
    assert in_camera_order(files, tmp_path, "sorted", "", "") == sorted(files)
    padded = [tmp_path / "image" / f"{i:06d}.png" for i in range(49)]
    assert in_camera_order(padded[::-1], tmp_path, None, "", "") == padded


# --- every importer: captures of unpadded names ------------------------------------------------
# Each writes the capture with camera POSES[n] for the file numbered n, listing or numbering
# the cameras in ``order`` where that is the format's way; returns the options to import it
# with and, per file as the records name it (``source``), its camera (K, cam2world) in the
# dataset's world, worked out here from what was written.

def transforms_json(root: Path, order: str):
    names = unpadded("{}.png", "sorted")  # listed as a COLMAP converter lists COLMAP's ids
    fixtures.write_transforms_json(root, [POSES[number(n)] for n in names], K, SIZE, names)
    return {}, {f"images/{n}": (K, POSES[number(n)]) for n in names}


def rgbd_folder(root: Path, order: str):
    stems = unpadded("frame-{}")
    fixtures.write_rgbd_folder(root, POSES, SIZE, stems)
    intrinsics = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    return intrinsics, {f"{s}.color.png": (K, POSES[number(s)]) for s in stems}


def colmap(root: Path, order: str):
    names = unpadded("{}.png", "sorted")  # COLMAP numbers images in the order it found them
    cameras = [fixtures.ColmapCamera(1, "PINHOLE", *SIZE, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])]
    images = [fixtures.ColmapImage(i + 1, *fixtures.world_to_camera(POSES[number(n)]), 1, n)
              for i, n in enumerate(names)]
    fixtures.write_colmap_capture(root, cameras, images)
    return {}, {n: (K, POSES[number(n)]) for n in names}


def scannet(root: Path, order: str):
    K_scannet = fixtures.shifted(K, -0.5)  # ScanNet's pixel centres are at integers
    fixtures.write_scannet(root, POSES, K_scannet, K_scannet, SIZE, SIZE)
    # the pose files hold 6 decimals: their own values are the cameras
    return {}, {f"color/{i}.jpg": (K, np.loadtxt(root / "pose" / f"{i}.txt")) for i in range(N)}


LLFF_HWF = (SIZE[1], SIZE[0], 29.0)


def llff(root: Path, order: str):
    names = unpadded("{}.png", order)  # row i is names[i]'s camera
    fixtures.write_llff(root, [POSES[number(n)] for n in names], LLFF_HWF, [(1.0, 9.0)] * N, names,
                        {"images": SIZE})
    focal = LLFF_HWF[2]
    K_llff = np.array([[focal, 0, SIZE[0] / 2], [0, focal, SIZE[1] / 2], [0, 0, 1]])
    return {"frame_order": order}, {n: (K_llff, POSES[number(n)]) for n in names}


IDR_SPHERE = fixtures.scale_matrix((0.3, -0.2, 1.1), 0.8)  # unit sphere -> the object's sphere


def idr(root: Path, order: str):
    names = unpadded("{}.png", order)  # world_mat_i is names[i]'s camera
    K_idr = fixtures.shifted(K, -0.5)  # IDR's pixel centres are at integers
    fixtures.write_idr(root, [K_idr] * N, [POSES[number(n)] for n in names], IDR_SPHERE, SIZE, names=names)
    # the views' world is IDR's normalised one: X_view = (X - centre) / radius; rotations stay
    truth = {}
    for n in names:
        pose = POSES[number(n)].copy()
        pose[:3, 3] = (pose[:3, 3] - IDR_SPHERE[:3, 3]) / IDR_SPHERE[0, 0]
        truth[n] = (K, pose)
    return {"frame_order": order}, truth


WRITERS = {"transforms-json": transforms_json, "rgbd-folder": rgbd_folder, "colmap": colmap, "scannet": scannet,
           "llff": llff, "idr": idr}


@pytest.mark.parametrize("fmt, order", [("transforms-json", None), ("rgbd-folder", None), ("colmap", None),
                                        ("scannet", None), ("llff", "natural"), ("llff", "sorted"),
                                        ("idr", "natural"), ("idr", "sorted")])
def test_unpadded_names_get_their_own_cameras_and_video_order(tmp_path, fmt, order):
    options, truth = WRITERS[fmt](tmp_path / "capture", order)
    _, frames = import_shard_verify(fmt, tmp_path / "capture", tmp_path, **options)
    assert sorted(f.record["source"] for f in frames) == sorted(truth)
    for frame in frames:
        K_true, pose_true = truth[frame.record["source"]]
        np.testing.assert_allclose(frame.record["K"], K_true, atol=1e-6, err_msg=frame.record["source"])
        np.testing.assert_allclose(frame.record["cam2world"], pose_true, atol=1e-6, err_msg=frame.record["source"])
    by_t = sorted(frames, key=lambda f: f.record["t"])
    assert [number(f.record["source"]) for f in by_t] == list(range(N))  # whichever order the cameras follow
    if fmt == "idr":  # each image's mask, matched in the same order
        for frame in frames:
            mask = cv2.imread(str(tmp_path / "capture" / "mask" / frame.record["source"]), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(frame.inst, (mask > 127).astype(np.uint16))

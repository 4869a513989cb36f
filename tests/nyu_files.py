"""A small nyu_depth_v2_labeled.mat in the official layout, written with h5py (MATLAB's arrays
transposed, strings behind references), and get_instance_masks.m transcribed: for the tests of
--format nyu and of evaluating its import."""

import h5py
import numpy as np

H, W = 12, 16
NAMES = ["wall", "floor", "chair", "table", "bed"]
SCENES = ["kitchen_0004", "kitchen_0004", "office_0001", "kitchen_0004", "office_0001"]


def nyu_arrays(n: int = 5, seed: int = 0, size: tuple[int, int] = (H, W)) -> dict:
    """Per image, as MATLAB indexes them (H, W, ...): smooth colour (a transposed or flipped
    read differs everywhere), depth in whole millimetres, labels 0..5 and instance numbers."""
    rng = np.random.default_rng(seed)
    h, w = size
    v, u = np.mgrid[0:h, 0:w]
    images = np.stack([np.stack([200 * u // w + 5 * i, 200 * v // h + 3 * i, 120 + 0 * u + 20 * i], -1) for i in range(n)])
    depths = rng.integers(500, 9000, (n, h, w)) / 1000.0
    labels = rng.integers(0, len(NAMES) + 1, (n, h, w))
    instances = rng.integers(0, 3, (n, h, w))
    instances[labels == 0] = 0
    return {"images": images.astype(np.uint8), "depths": depths.astype(np.float32),
            "labels": labels.astype(np.uint16), "instances": instances.astype(np.uint8)}


def write_strings(f, name: str, strings: list[str]) -> None:
    """A MATLAB cell of strings as v7.3 stores it: (1, n) references to (len, 1) uint16 chars."""
    refs = f.create_dataset(name, (1, len(strings)), dtype=h5py.ref_dtype)
    for i, text in enumerate(strings):
        chars = f.create_dataset(f"#refs#/{name}{i}", data=np.array([[ord(c)] for c in text], np.uint16))
        refs[0, i] = chars.ref


def write_labeled(path, arrays: dict, names=NAMES, scenes=SCENES, skip=()):
    """The file in the official layout: MATLAB's H x W x 3 x N is (N, 3, W, H) in h5py."""
    with h5py.File(path, "w", userblock_size=512) as f:
        layout = {"images": arrays["images"].transpose(0, 3, 2, 1),
                  **{k: arrays[k].transpose(0, 2, 1) for k in ("depths", "labels", "instances")}}
        for name, data in layout.items():
            if name not in skip:
                f.create_dataset(name, data=data)
        if "names" not in skip:
            write_strings(f, "names", names)
        if scenes is not None:
            write_strings(f, "scenes", scenes)
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Tue Dec 22 07:00:00 2026 HDF5 schema 1.00 .")
    return path


def toolbox_instances(labels: np.ndarray, instances: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """get_instance_masks.m transcribed: unique (label, instance) rows, the (0, 0) row removed,
    a mask per row in order; label 0 is unlabelled (void) here."""
    pairs = sorted({(int(a), int(b)) for a, b in zip(labels.ravel(), instances.ravel()) if a > 0})
    ids = np.zeros(labels.shape, np.uint16)
    for k, (label, number) in enumerate(pairs):
        ids[(labels == label) & (instances == number)] = k + 1
    return ids, [label for label, _ in pairs]

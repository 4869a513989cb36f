"""What is scored and against what truth: the pixels of a frame a protocol evaluates, its
foreground, and the two ground truths (instance ids, and the class id of each pixel's
instance)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nrc_data.contract.records import Frame
from nrc_data.run.errors import ConfigError

# The paper's protocol: the 20 largest THOR categories it lists, and the ceiling. Wall, Sofa,
# ShelvingUnit, FloorLamp and HousePlant are not in its list.
PAPER_CLASSES = ("ArmChair", "Bathtub", "BathtubBasin", "Bed", "Cabinet", "Drawer", "Dresser", "Chair",
                 "CounterTop", "Curtains", "Desk", "Desktop", "CoffeeTable", "DiningTable", "SideTable", "Floor",
                 "Fridge", "Television", "TVStand", "Toilet", "Ceiling")
PROTOCOLS = ("paper", "all")
# Left out of FG-ARI and of the objects of depth ordering, named in any case: THOR's Wall, NYU's
# wall (its names are lower case), a class map's.
BACKGROUND_CLASSES = ("Wall", "Floor", "Ceiling")
_BACKGROUND = {name.lower() for name in BACKGROUND_CLASSES}


def check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ConfigError("protocol", f"must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")


def protocol_masks(frame: Frame, protocol: str) -> tuple[np.ndarray, np.ndarray]:
    """(evaluated pixels, foreground pixels) (H, W) bool for a frame under a protocol."""
    check_protocol(protocol)
    classes = {int(k): v["class_name"] for k, v in frame.record["instances"].items()}
    ids = np.unique(frame.inst)
    keep = {int(i) for i in ids if i and (protocol == "all" or classes.get(int(i)) in PAPER_CLASSES)}
    fg = {int(i) for i in keep if str(classes.get(int(i))).lower() not in _BACKGROUND}
    return np.isin(frame.inst, list(keep)), np.isin(frame.inst, list(fg))


def why_nothing_scored(protocol: str, class_names: dict[int, str]) -> str:
    """Why frames with instance maps (of the classes ``class_names`` names) gave nothing to
    score under ``protocol``, in words: under the paper's, none of their classes is its."""
    names = sorted(set(class_names.values()))
    shown = ", ".join(names[:6]) + (f" and {len(names) - 6} more" if len(names) > 6 else "")
    if protocol == "paper" and not set(names) & set(PAPER_CLASSES):
        return (f"no pixel is of the paper's {len(PAPER_CLASSES)} THOR categories (the frames' classes: {shown}); "
                "`protocol` all scores every pixel with an instance, or an import's class map can name its classes "
                "as THOR does")
    return f"the protocol keeps no pixel of the frames (their classes: {shown})"


def class_map(frame: Frame) -> np.ndarray:
    """(H, W) int64 class id of each pixel's instance (0 for void and for instances the
    frame's record does not name)."""
    lookup = np.zeros(int(frame.inst.max(initial=0)) + 1, np.int64)
    for k, v in frame.record["instances"].items():
        if int(k) < len(lookup):
            lookup[int(k)] = int(v["class_id"])
    return lookup[frame.inst]


@dataclass
class Truth:
    """A frame's ground truth under a protocol. All (H, W)."""

    instances: np.ndarray  # instance ids
    classes: np.ndarray  # class id of each pixel's instance
    scored: np.ndarray  # bool: the pixels the protocol evaluates
    foreground: np.ndarray  # bool: the scored pixels that are not Wall, Floor or Ceiling

    @property
    def background(self) -> np.ndarray:
        """bool (H, W): the scored pixels that are not foreground."""
        return self.scored & ~self.foreground


def mask_truth(frame: Frame) -> Truth:
    """A mask-only frame's truth (one instance, its foreground): every pixel scored, the
    instance's pixels foreground (of its class; the background is class 0)."""
    return Truth(frame.inst, class_map(frame), np.ones(frame.inst.shape, bool), frame.inst > 0)


def frame_truth(frame: Frame, protocol: str) -> Truth:
    scored, foreground = protocol_masks(frame, protocol)
    return Truth(frame.inst, class_map(frame), scored, foreground)

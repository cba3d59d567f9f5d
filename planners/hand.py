"""The Franka Panda hand as boxes in the gripper frame, and the cell's pre-grasp distance.

One home for the hand's geometry: the planners' admissibility test, the width estimate, the
simulator's gripper and the service's ``/info`` all read these numbers (CONVENTIONS.md, "The
gripper"). numpy only, so the service imports it without ``sim/``.

Gripper frame (CONVENTIONS.md): origin at the TCP midway between the fingertips, x = closing axis,
z = approach axis (hand -> object). Boxes are ``(lo (3,), hi (3,))`` corners in that frame, with the
fingers fully open (0.08 m). Measured from the collision meshes in
``pybullet_data/franka_panda/meshes/collision`` as ``sim/gripper.py`` places them (hand mesh turned
-90 deg about z and ``TCP_OFFSET`` behind the TCP; each finger's pad at +-width/2)::

    hand.obj   mesh x [-0.0316, 0.0316]  y [-0.1040, 0.1004]  z [-0.0259, 0.0660]
    finger.obj mesh x [-0.0105, 0.0105]  y [ 0.0000, 0.0264]  z [ 0.0001, 0.0538]

Boxes over-approximate the meshes (the palm's rounded ends, the fingers' taper), which is the
safe side for a collision test.
"""
from __future__ import annotations

import numpy as np

__all__ = ["MAX_OPENING", "FINGER_DEPTH", "FINGER_LENGTH", "FINGER_WIDTH", "FINGER_THICKNESS", "TCP_OFFSET",
           "PRE_GRASP_DISTANCE", "PALM_BOX", "finger_boxes", "closing_region", "hand_boxes", "swept_boxes",
           "box_corners", "describe"]

#: m, jaw opening of the Panda hand (CONVENTIONS.md).
MAX_OPENING = 0.08
#: m, usable pad length behind the fingertips (CONVENTIONS.md; the mesh is 0.0538 m long).
FINGER_DEPTH = 0.05
#: m, finger mesh length along the approach axis.
FINGER_LENGTH = 0.0538
#: m, finger mesh extent along y (across the pad).
FINGER_WIDTH = 0.021
#: m, finger mesh extent along x (behind the pad face).
FINGER_THICKNESS = 0.0264
#: m, flange -> fingertip along the approach: finger joint origin 0.0584 + finger mesh 0.0538.
TCP_OFFSET = 0.0584 + 0.0538
#: m, the cell starts its straight approach this far back along -z from the grasp (sim.trial).
PRE_GRASP_DISTANCE = 0.05
#: The palm (hand.obj), gripper frame: x [-0.1040, 0.1004], y +-0.0316, z from the flange
#: (-TCP_OFFSET - 0.0259) to -TCP_OFFSET + 0.0660.
PALM_BOX = (np.array([-0.1040, -0.0316, -TCP_OFFSET - 0.0259]), np.array([0.1004, 0.0316, -TCP_OFFSET + 0.0660]))


def finger_boxes(width: float = MAX_OPENING) -> list[tuple[np.ndarray, np.ndarray]]:
    """The two finger boxes at opening ``width`` (m): pads at x = +-width/2, fingertips at z = 0."""
    if not (np.isfinite(width) and 0.0 <= width <= MAX_OPENING + 1e-9):
        raise ValueError(f"width: expected [0, {MAX_OPENING}] m, got {width!r}")
    h = width / 2
    y, z0 = FINGER_WIDTH / 2, -FINGER_LENGTH
    return [(np.array([h, -y, z0]), np.array([h + FINGER_THICKNESS, y, 0.0])),
            (np.array([-h - FINGER_THICKNESS, -y, z0]), np.array([-h, y, 0.0]))]


def closing_region(width: float = MAX_OPENING) -> tuple[np.ndarray, np.ndarray]:
    """What the pads sweep when they close: |x| <= width/2, |y| <= half a pad, z in [-FINGER_DEPTH, 0]."""
    h, y = width / 2, FINGER_WIDTH / 2
    return np.array([-h, -y, -FINGER_DEPTH]), np.array([h, y, 0.0])


def hand_boxes(width: float = MAX_OPENING) -> list[tuple[np.ndarray, np.ndarray]]:
    """Fingers then palm: everything of the hand that can hit something."""
    return [*finger_boxes(width), PALM_BOX]


def swept_boxes(width: float = MAX_OPENING, pre_grasp: float = PRE_GRASP_DISTANCE) -> list[tuple[np.ndarray, np.ndarray]]:
    """The hand's boxes swept along its straight approach from ``pre_grasp`` m back (-z) to the
    grasp: a box translated along its own z axis sweeps the same box lengthened backwards."""
    if not (np.isfinite(pre_grasp) and pre_grasp >= 0):
        raise ValueError(f"pre_grasp: expected metres >= 0, got {pre_grasp!r}")
    out = []
    for lo, hi in hand_boxes(width):
        lo = lo.copy()
        lo[2] -= pre_grasp
        out.append((lo, hi))
    return out


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box."""
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    return np.where(sel, hi, lo)


def describe() -> dict:
    """The numbers a client needs (``GET /info``): metres, gripper frame."""
    def box(b):
        return {"lo": [round(float(v), 5) for v in b[0]], "hi": [round(float(v), 5) for v in b[1]]}

    return {"hand": "franka_panda", "max_opening": MAX_OPENING, "finger_depth": FINGER_DEPTH,
            "pre_grasp_distance": PRE_GRASP_DISTANCE, "tcp_offset": round(TCP_OFFSET, 5),
            "fingers": [box(b) for b in finger_boxes()], "palm": box(PALM_BOX), "closing_region": box(closing_region()),
            "frame": "TCP between the fingertips; x closing, z approach (hand -> object)"}

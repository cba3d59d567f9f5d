"""A PNG of one attempt: the cloud the service saw (coloured by instance), its crop centres and
the executed grasp drawn as the open Panda hand, in a 3-D view and from above."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_attempt", "gripper_lines"]

OPENING = 0.08  # m (CONVENTIONS.md)
FINGER_DEPTH = 0.05  # m


def gripper_lines(T_world_grasp: np.ndarray, width: float = OPENING) -> list[np.ndarray]:
    """(2, 3) world-frame segments of the open hand: two fingers ending at the TCP plane, the palm,
    and a stem back along the approach axis (gripper x = closing, z = approach)."""
    h, d = width / 2, FINGER_DEPTH
    segs = [[(-h, 0, -d), (-h, 0, 0)], [(h, 0, -d), (h, 0, 0)], [(-h, 0, -d), (h, 0, -d)], [(0, 0, -d), (0, 0, -2 * d)]]
    T = np.asarray(T_world_grasp, np.float64)
    return [np.asarray(s) @ T[:3, :3].T + T[:3, 3] for s in segs]


def plot_attempt(log: dict[str, Any], attempt: int = 0, path: str | Path = "episode.png", cloud=None) -> Path:
    """Draw ``log['attempts'][attempt]``; ``cloud`` = (points, labels) when the log holds no clouds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    att = log["attempts"][attempt]
    req = att["encode"]["request"]
    if cloud is None:
        if "points" not in req:
            raise ValueError("log holds no cloud (run with clouds stored, or pass cloud=)")
        cloud = (req["points"], req["labels"])
    pts, lab = np.asarray(cloud[0]), np.asarray(cloud[1])
    rng = np.random.default_rng(0)
    # The table (label -1) is most of a cloud: drawn thinned and grey, so the objects stay visible.
    obj, bg = np.flatnonzero(lab >= 0), np.flatnonzero(lab < 0)
    keep_obj, keep_bg = rng.permutation(obj)[:6000], rng.permutation(bg)[:1500]
    table = pts[keep_bg]
    pts, lab = pts[keep_obj], lab[keep_obj]
    centers = np.array([c["center"] for c in att["encode"]["response"]["crops"]]).reshape(-1, 3)
    fig = plt.figure(figsize=(10, 4.8))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    for ax, dims in ((ax3, (0, 1, 2)), (ax2, (0, 1))):
        ax.scatter(*[table[:, i] for i in dims], c="0.8", s=1.0, linewidths=0)
        ax.scatter(*[pts[:, i] for i in dims], c=lab, cmap="tab10", s=1.5, vmin=0, vmax=9, linewidths=0)
        if len(centers):
            ax.scatter(*[centers[:, i] for i in dims], c="k", marker="x", s=30)
        if att.get("grasp") is not None:
            colour = "tab:green" if att["outcome"] == "success" else "tab:red"
            for seg in gripper_lines(att["grasp"]):
                ax.plot(*[seg[:, i] for i in dims], color=colour, lw=2.5)
    # Limits over the cloud and the hand, equal on every axis: a grasp drawn with squashed axes
    # looks tilted when it is not.
    hand = gripper_lines(att["grasp"]) if att.get("grasp") is not None else []
    ext = np.vstack([pts if len(pts) else table, *hand])
    lo, hi = ext.min(0), ext.max(0)
    mid, span = (lo + hi) / 2, max(float((hi - lo).max()), 0.1) / 2 + 0.01
    ax3.set(xlim=(mid[0] - span, mid[0] + span), ylim=(mid[1] - span, mid[1] + span), zlim=(0, 2 * span),
            xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    ax3.set_box_aspect((1, 1, 1))
    ax3.view_init(elev=35, azim=-60)
    ax2.set(xlim=(mid[0] - span, mid[0] + span), ylim=(mid[1] - span, mid[1] + span), xlabel="x (m)",
            ylabel="y (m)", aspect="equal", title="from above")
    g = att["plan"]["response"]["grasps"]
    q = f"q={g[0]['quality']:.2f} c={g[0]['collision']:.2f}" if g else "no grasp"
    fig.suptitle(f"{log['episode']} attempt {attempt}: {att['outcome']} ({q}; {log['server']['name']}, "
                 f"{log['config']['planner']['method']}; {att['n_points']} points, {len(centers)} crops)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

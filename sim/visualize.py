"""A quick look at one stored scene: its re-rendered cloud and grasps coloured by robustness."""
from __future__ import annotations

import numpy as np

__all__ = ["plot_scene"]


def plot_scene(data: dict, scene: int, path: str, max_points: int = 4000, axis_len: float = 0.03) -> dict:
    """Write a PNG of scene ``scene`` of ``load_dataset`` output: cloud in grey, each collision-free
    grasp as its TCP coloured by robustness (viridis) with its approach axis (the segment ends
    at the TCP), colliding grasps as red crosses. Returns the counts drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.pose import quat_to_matrix
    from sim.dataset import render_scene, scene_grasps

    if scene not in data["specs"]:
        raise ValueError(f"scene: {scene} is not in this dataset (have {min(data['specs'])}..{max(data['specs'])})")
    cloud = render_scene(data["specs"][scene])
    g = scene_grasps(data, scene)
    rng = np.random.default_rng(0)
    pts = cloud.points[rng.permutation(len(cloud.points))[:max_points]]
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(*pts.T, s=1, c="0.6")
    free = g["collision"] == 0
    z = quat_to_matrix(g["quaternion"].astype(np.float64))[:, :, 2] if len(g["quaternion"]) else np.zeros((0, 3))
    t = g["position"]
    cmap = plt.get_cmap("viridis")
    for i in np.nonzero(free)[0]:
        c = cmap(float(g["robustness"][i]))
        ax.plot(*np.stack([t[i] - axis_len * z[i], t[i]]).T, color=c, lw=1)
    sc = ax.scatter(*t[free].T, c=g["robustness"][free], cmap=cmap, vmin=0, vmax=1, s=12)
    ax.scatter(*t[~free].T, c="r", marker="x", s=6, alpha=0.3)
    fig.colorbar(sc, ax=ax, shrink=0.6, label="robustness")
    ax.set_title(f"scene {scene}: {int(free.sum())} collision-free, {int((~free).sum())} colliding grasps")
    lo, hi = pts.min(0), pts.max(0)
    mid, half = (lo + hi) / 2, float((hi - lo).max()) / 2 + 0.02
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(0, 2 * half)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"points": int(len(pts)), "free": int(free.sum()), "colliding": int((~free).sum())}

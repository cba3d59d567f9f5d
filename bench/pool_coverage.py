"""Where MAF's ``pool_k`` points lie (clients/replay/RESULTS.md Z): on a dataset's collision-free
grasps, the distance of the K-th nearest crop point from the closing-region centre, and the share
of the K points each ``pool_metric`` keeps inside the light PointNetGPD's box (``gpd_region``).

    python -m bench.pool_coverage data/v2/val --k 64 --n-points 512 --batches 40
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

__all__ = ["pool_coverage"]


def pool_coverage(points: np.ndarray, R: np.ndarray, t_rel: np.ndarray, k: int, box) -> dict:
    """points (M, N, 3) each grasp's centred crop, R (M, 3, 3), t_rel (M, 3): per metric, the K-th
    nearest distance (m) from the closing-region centre (per grasp) and the share of the K kept
    points inside ``box`` = (h_x, h_y, z_0, z_1) in the grasp frame (per grasp)."""
    from bench.ranking_gap import inside_box
    from model.fusion import CLOSING_CENTRE_Z, closing_neighbours

    if k < 1 or k > points.shape[1]:
        raise ValueError(f"k: expected 1 to {points.shape[1]} (points per crop), got {k}")
    P, Rt, t = (torch.from_numpy(np.ascontiguousarray(a, np.float32)) for a in (points, R, t_rel))
    inside = inside_box(points, R, t_rel, box)
    centre = t_rel + CLOSING_CENTRE_Z * R[:, :, 2]
    d = np.sort(np.linalg.norm(points - centre[:, None], axis=-1), axis=1)
    out = {"kth_distance": d[:, k - 1]}
    for name, b in (("sphere", None), ("hand", box)):
        idx = closing_neighbours(P, Rt, t, k, box=b).numpy()
        out[f"in_box_{name}"] = np.take_along_axis(inside, idx, 1).mean(1)
    return out


def main(argv=None) -> None:
    from model.config import get_config
    from sim.trainset import GraspTrainSet

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--n-points", type=int, default=512)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--max-grasps", type=int, default=3000)
    a = ap.parse_args(argv)
    box = get_config("equigqnet").gpd_region
    src = GraspTrainSet(a.data, a.n_points, 0.1, augment=False, grasps_per_crop=32, max_grasps=a.max_grasps, seed=0)
    cols: dict[str, list] = {}
    for i in range(min(src.n_batches(), a.batches)):
        b = src.batch(0, i)
        keep = b.c < 0.5
        r = pool_coverage(b.points[b.crop_index][keep], b.R[keep], b.t_rel[keep], a.k, box)
        for key, v in r.items():
            cols.setdefault(key, []).append(v)
    res = {key: np.concatenate(v) for key, v in cols.items()}
    dist = np.percentile(res["kth_distance"], [10, 50, 90]) * 1000
    print(json.dumps({"grasps": int(len(res["kth_distance"])), "k": a.k, "n_points": a.n_points,
                      "kth_distance_mm_p10_p50_p90": [round(float(x), 1) for x in dist],
                      "in_box_sphere": round(float(res["in_box_sphere"].mean()), 3),
                      "in_box_hand": round(float(res["in_box_hand"].mean()), 3)}))


if __name__ == "__main__":
    main()

"""Raw points per crop as the camera sees them (issue 12; the figures in data/README.md, "Protocol").

Ten val-split scenes (``generate_scene`` seeds 1000-1009, 1-12 objects), one crop per visible
instance at its labelled centroid, r_c = 0.1 m. Per crop: object points (labels >= 0: the instance
and any neighbour inside r_c), the instance's own points, all points (table included); per cloud
its size and the share of table points more than 5 mm above the table.

Run: ``python -m bench.camera_points [--noise] [--object-set household]`` (``--noise``: the default
``DepthNoise`` on; val objects of that set).
The data-v1 figures come from the same script at the commit before the v2 camera (no ``--noise``).
"""
from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np


def main(noise: bool = False, seeds=range(1000, 1010), radius: float = 0.1, object_set: str = "pybullet") -> dict:
    from sim.objects import load_object_set
    from sim.scene import build_scene, generate_scene
    from sim.world import World

    objs = load_object_set(object_set)
    ids = objs.usable_ids("val")
    objects, own, crop, high, clouds, table_n, table_high = [], [], [], [], [], 0, 0
    with World() as w:
        for seed in seeds:
            spec = generate_scene(seed, ids, world=w, object_set=object_set)
            if noise:
                from sim.world import DepthNoise

                spec = dataclasses.replace(spec, camera=dataclasses.replace(spec.camera, noise=DepthNoise()))
            data = build_scene(spec, w, object_set=objs).render()
            P, L = data.points.astype(np.float64), data.labels
            clouds.append(len(P))
            tab = L < 0
            table_n += int(tab.sum())
            table_high += int((P[tab, 2] > 0.005).sum())
            for i in range(len(spec.objects)):
                m = L == i
                if not m.any():
                    continue
                near = np.linalg.norm(P - P[m].mean(0), axis=1) <= radius
                objects.append(int((near & (L >= 0)).sum()))
                own.append(int(m.sum()))
                crop.append(int(near.sum()))
                high.append(int((near & tab & (P[:, 2] > 0.005)).sum()))

    def q(x):
        return {"median": float(np.median(x)), "p10": float(np.percentile(x, 10))}

    return {"object_set": object_set, "noise": noise, "n_scenes": len(clouds), "n_crops": len(objects), "object_points_per_crop": q(objects),
            "own_instance_points": q(own), "all_points_per_crop": q(crop),
            "cloud_points": {"min": int(min(clouds)), "median": float(np.median(clouds)), "max": int(max(clouds))},
            "table_points_above_5mm": {"share": table_high / table_n if table_n else None,
                                       "per_crop_median": float(np.median(high)), "per_crop_max": int(max(high))}}


if __name__ == "__main__":
    args = sys.argv[1:]
    oset = args[args.index("--object-set") + 1] if "--object-set" in args else "pybullet"
    print(json.dumps(main(noise="--noise" in args, object_set=oset), indent=1))

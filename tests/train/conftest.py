"""A small real dataset folder for the trainer: real settled scenes and real re-rendered clouds
(``sim``), with grasp labels from a geometric rule instead of physics trials so that the folder is
built in seconds and the labels are learnable from (R, t - c):

* robustness falls linearly from 1 at the mask centroid to 0 at 3 cm in the table plane;
* a grasp more than 1 cm below the centroid collides (robustness 0, no trials), as in the format.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model.pose import matrix_to_quat
from sim.dataset import GenerationConfig, _write_manifest, code_version, write_shard

GRASPS_PER_OBJECT = 48


def _top_down(yaw: np.ndarray) -> np.ndarray:
    x = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], 1)
    z = np.tile([0.0, 0.0, -1.0], (len(yaw), 1))
    return np.stack([x, np.cross(z, x), z], axis=2)


def make_toy_dataset(out, cache, seeds=(11, 12), split="train") -> dict:
    from sim.objects import load_object_set
    from sim.scene import generate_scene
    from sim.trainset import scene_cloud

    ids = load_object_set("pybullet").usable_ids("train")
    cfg = GenerationConfig(split=split, scenes_per_shard=1, n_trials=25)
    shards = {}
    for k, seed in enumerate(seeds):
        spec = generate_scene(seed, ids, (2, 3), "pybullet").to_json()
        pts, lab = scene_cloud(spec, cache)
        rng = np.random.default_rng(seed)
        cols = {n: [] for n in ("scene", "instance", "position", "quaternion", "successes", "trials", "collision",
                                "sampler")}
        for inst in np.unique(lab[lab >= 0]):  # -1 is the table
            cen = pts[lab == inst].astype(np.float64).mean(0)
            n = GRASPS_PER_OBJECT
            t = cen + np.c_[rng.uniform(-0.04, 0.04, (n, 2)), rng.uniform(-0.025, 0.015, n)]
            R = _top_down(rng.uniform(0, np.pi, n))
            q = np.clip(1 - np.linalg.norm(t[:, :2] - cen[:2], axis=1) / 0.03, 0, 1)
            col = t[:, 2] < cen[2] - 0.01
            cols["scene"] += [k] * n
            cols["instance"] += [int(inst)] * n
            cols["position"].append(t)
            cols["quaternion"].append(matrix_to_quat(R))
            cols["trials"] += np.where(col, 0, 25).tolist()
            cols["successes"] += np.where(col, 0, np.round(q * 25)).astype(int).tolist()
            cols["collision"] += col.astype(int).tolist()
            cols["sampler"] += [0] * n
        arrays = {n: (np.concatenate(v) if n in ("position", "quaternion") else np.asarray(v)) for n, v in cols.items()}
        meta = {"format": "equigq-grasps/1", "shard": k, "first_scene": k, "n_scenes": 1, "config": cfg.identity(),
                "code": code_version(), "seconds": 1.0, "cpu_seconds": 1.0}
        shards[f"shard_{k:05d}"] = write_shard(out, k, [spec], arrays, meta)
    man = {"format": "equigq-grasps/1", "config": cfg.identity(), "code": code_version(), "shards": shards}
    _write_manifest(out, man)
    return json.loads((out / "manifest.json").read_text())


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="session")
def toy_data(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("toy")
    make_toy_dataset(out, cache_dir)
    return out


@pytest.fixture(autouse=True)
def _one_thread():
    # Measured on the shared 2-core machine: two intra-op threads made a tiny step 10x slower
    # (they spin against the other processes); one thread is also what makes runs bit-reproducible.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)

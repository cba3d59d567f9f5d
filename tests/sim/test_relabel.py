"""``sim.relabel``: a copy of a dataset whose collision label is the cell's approach; the source is
kept, only grasps the label called free change, and each change is one the cell's approach makes."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sim.dataset import load_dataset, verify

VAL = Path(__file__).resolve().parents[2] / "data" / "v2" / "val"


@pytest.fixture(scope="module")
def one_shard(tmp_path_factory):
    """The first shard of data/v2/val (one mixed scene, 215 grasps) as a dataset of its own."""
    src = tmp_path_factory.mktemp("src")
    man = json.loads((VAL / "manifest.json").read_text())
    man["shards"] = {"shard_00000": man["shards"]["shard_00000"]}
    shutil.copy(VAL / "shard_00000.npz", src)
    (src / "manifest.json").write_text(json.dumps(man))
    return src


def test_relabel_turns_approach_collisions_into_collisions_and_nothing_else(one_shard, tmp_path):
    from model.pose import Pose, quat_to_matrix
    from sim.gripper import Gripper
    from sim.relabel import approach_stopped, relabel_approach
    from sim.scene import SceneSpec, build_scene
    from sim.world import World

    before = (one_shard / "shard_00000.npz").read_bytes()
    res = relabel_approach(one_shard, tmp_path / "dst")
    assert verify(tmp_path / "dst") == [] and (one_shard / "shard_00000.npz").read_bytes() == before
    a, b = load_dataset(one_shard), load_dataset(tmp_path / "dst")
    changed = np.flatnonzero(a["collision"] != b["collision"])
    assert res["stopped"] == len(changed) > 0 and res["free_before"] == int((a["collision"] == 0).sum())
    assert np.all(a["collision"][changed] == 0) and np.all(b["collision"][changed] == 1)
    assert np.all(b["trials"][changed] == 0) and np.all(b["robustness"][changed] == 0)
    keep = np.setdiff1d(np.arange(len(a["scene"])), changed)
    for k in ("successes", "trials", "collision", "position", "quaternion", "sampler"):
        assert np.array_equal(a[k][keep], b[k][keep]), k
    # one changed and one unchanged free grasp, checked again by the cell's own approach
    free_kept = keep[a["collision"][keep] == 0]
    rows = [changed[0], free_kept[0]]
    with World() as world:
        scene = build_scene(SceneSpec.from_json(a["specs"][int(a["scene"][rows[0]])]), world)
        gripper = Gripper(world)  # before the saved state: a restore needs the same bodies
        state = world.save_state()
        R = quat_to_matrix(a["quaternion"][rows].astype(np.float64))
        poses = [Pose(R[k], a["position"][i].astype(np.float64)) for k, i in enumerate(rows)]
        assert approach_stopped(scene, gripper, poses, state).tolist() == [True, False]
    # a rerun resumes (nothing left to do); the source cannot be its own target
    assert relabel_approach(one_shard, tmp_path / "dst") == res
    with pytest.raises(ValueError, match="dst"):
        relabel_approach(one_shard, one_shard)

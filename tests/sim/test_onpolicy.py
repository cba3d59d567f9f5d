"""On-policy picks (``equigq data onpolicy``, sim/onpolicy.py): real scenes, a real (shrunk)
EquiGQNet, the real planner and physics labels; tiny budgets so that the folder takes seconds."""
from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from sim.dataset import ShardCorrupt, load_dataset, scene_seed, stats, verify, write_shard
from sim.onpolicy import distinct_picks
from tests.service.helpers import tiny_checkpoint
from tests.train.conftest import _one_thread  # noqa: F401 -- autouse: one torch thread, as in training

TRIALS = 2
PICKS = 2
#: two scenes of 1-2 objects, a CEM of 2 rounds x 16 on 32 seeds: the same code path as the paper's budget
ARGS = ["--scenes", "2", "--seed", "3", "--max-objects", "2", "--trials", str(TRIALS), "--early-stop", "0",
        "--label", "fast", "--cem-iterations", "2", "--cem-samples", "16", "--cem-seeds", "32",
        "--workers", "1", "--threads", "1"]




@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("w") / "tiny.pt")


def _text(res) -> str:
    """The output with rich's error box and line wrapping undone."""
    return " ".join(re.sub("[│╭╮╰╯─]", " ", res.output).split())


def _run(weights, out, *extra):
    return CliRunner().invoke(app, ["data", "onpolicy", "--weights", str(weights), "--out", str(out), *ARGS,
                                    "--picks-per-object", str(PICKS), *extra])


@pytest.fixture(scope="module")
def folder(weights, tmp_path_factory):
    out = tmp_path_factory.mktemp("onpolicy")
    torch.set_num_threads(1)
    res = _run(weights, out)
    assert res.exit_code == 0, res.output
    return out, res.output


def test_writes_a_verified_shard_per_scene_of_labelled_planner_picks(folder, weights):
    out, output = folder
    assert verify(out) == []
    man = json.loads((out / "manifest.json").read_text())
    assert sorted(man["shards"]) == ["shard_00000", "shard_00001"]
    d = load_dataset(out)
    n = len(d["scene"])
    assert n > 0 and man["totals"]["n_grasps"] == n
    assert np.all(d["sampler"] == 9)  # Sampler.PLANNER_PICK
    assert np.all(d["trials"] <= TRIALS) and np.all(d["successes"] <= d["trials"])
    assert np.all(d["trials"][d["collision"] == 1] == 0) and np.all(d["trials"][d["collision"] == 0] == TRIALS)
    assert 0 <= d["robustness"].min() and d["robustness"].max() <= 1
    # the network's own scores sit next to the labels
    assert d["net_q"].dtype == np.float32 and len(d["net_q"]) == len(d["net_c"]) == n
    assert np.all((d["net_q"] >= 0) & (d["net_q"] <= 1))
    # at most PICKS per object, and the manifest says who proposed them with which planner
    per_obj = np.unique(np.c_[d["scene"], d["instance"]], axis=0, return_counts=True)[1]
    assert per_obj.max() <= PICKS
    from model.evaluator import GraspEvaluator

    wid = GraspEvaluator.from_checkpoint(weights).weights_id
    assert man["config"]["weights_id"] == wid and man["proposer"]["weights_id"] == wid
    assert man["config"]["cem"] == {"iterations": 2, "samples": 16, "elite_frac": 0.25, "seeds_per_crop": 32,
                                    "seed_noise_deg": 15.0}
    assert man["planner"]["picks_per_object"] == PICKS and man["mix"]["name"] == "onpolicy"
    assert len(man["code"]["pick_code_sha256"]) == 16 and man["code"]["label_code_sha256"]
    # stats know the new sampler code and compare the network with the labels
    s = stats(out)
    assert s["per_sampler"]["planner_pick"]["n"] == n
    fp = float(((d["net_q"] >= 0.5) & (d["robustness"] < 0.5)).mean())
    assert s["network_vs_label"]["false_positive_rate"] == pytest.approx(fp)
    # each object's first row is its best pick (the one the planner would execute)
    keys = list(zip(d["scene"].tolist(), d["instance"].tolist()))
    first = [i for i, key in enumerate(keys) if key not in keys[:i]]
    assert all(d["net_q"][i] * (1 - d["net_c"][i]) >= d["net_q"][j] * (1 - d["net_c"][j]) - 1e-6
               for i in first for j in range(n) if keys[j] == keys[i])
    best = s["network_vs_label"]["best_per_object"]
    assert best["n"] == len(first) and best["positive_rate"] == pytest.approx(float((d["robustness"][first] >= 0.5).mean()))
    assert "planner_pick" in output and "network vs label" in output and "false positives" in output


def test_stored_grasps_are_the_planners_admissible_distinct_picks(folder, weights):
    from model.evaluator import GraspEvaluator
    from model.pose import quat_to_matrix
    from planners.admissibility import check_admissibility
    from planners.cem import CEMParams
    from sim.dataset import render_scene
    from sim.grasps import observe
    from sim.onpolicy import planner_picks

    out, _ = folder
    d = load_dataset(out)
    ev = GraspEvaluator.from_checkpoint(weights)
    for si in sorted(d["specs"]):
        with np.load(out / f"shard_{si:05d}.npz") as z:
            meta = json.loads(str(z["meta"]))
        cloud = render_scene(d["specs"][si])
        observed = observe(cloud)
        m = d["scene"] == si
        R = quat_to_matrix(d["quaternion"][m].astype(np.float64))
        t = d["position"][m].astype(np.float64)
        assert check_admissibility(R, t, observed).ok.all()
        # the same plan again gives the same picks: they are the planner's, not sampled ones
        sp = planner_picks(ev, cloud.points, cloud.labels, observed, k=PICKS,
                           params=CEMParams(iterations=2, samples=16, seeds_per_crop=32),
                           seed=meta["scene_seed"])
        assert len(sp.picks) == int(m.sum()) == meta["picks"]
        np.testing.assert_allclose(np.array([p.t for p in sp.picks]), t, atol=1e-6)
        np.testing.assert_allclose(np.array([p.net_q for p in sp.picks]), d["net_q"][m], atol=1e-6)
        assert [p.instance for p in sp.picks] == d["instance"][m].tolist()
        for inst in np.unique(d["instance"][m]):
            k = d["instance"][m] == inst
            assert len(distinct_picks(R[k], t[k], PICKS)) == int(k.sum())  # no two are one grasp
            # each pick is within r_c of its object's visible centroid, the crop it was scored on
            centroid = cloud.points[cloud.labels == inst].astype(np.float64).mean(0)
            assert np.linalg.norm(t[k] - centroid, axis=1).max() <= ev.crop_radius + 1e-6


def test_resume_adds_nothing_and_a_changed_option_is_refused_naming_it(folder, weights, tmp_path):
    out, _ = folder
    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    before = {p.name: p.read_bytes() for p in copy.glob("shard_*.npz")}
    res = _run(weights, copy)
    assert res.exit_code == 0, res.output
    assert {p.name: p.read_bytes() for p in copy.glob("shard_*.npz")} == before
    assert json.loads((copy / "manifest.json").read_text())["shards"] == \
        json.loads((out / "manifest.json").read_text())["shards"]
    res = _run(weights, copy, "--picks-per-object", "3")
    assert res.exit_code == 2 and "--picks-per-object" in _text(res) and "picks_per_object" in _text(res)
    res = _run(weights, copy, "--cem-iterations", "3")
    assert res.exit_code == 2 and "--cem-iterations" in _text(res)
    # the generator's scenes are other scenes: another folder
    res = _run(weights, copy, "--scene-seeds", "generate")
    assert res.exit_code == 2 and "--scene-seeds" in _text(res)
    assert {p.name: p.read_bytes() for p in copy.glob("shard_*.npz")} == before
    # and a generator's folder is not extended with planner picks
    from tests.train.conftest import make_toy_dataset

    toy = tmp_path / "toy"
    toy.mkdir()
    make_toy_dataset(toy, tmp_path / "cache", seeds=(11,))
    res = _run(weights, toy)
    assert res.exit_code == 2 and "differs in" in _text(res) and "kind" in _text(res)


def test_bad_weights_are_a_usage_error_naming_the_option(tmp_path):
    res = CliRunner().invoke(app, ["data", "onpolicy", "--weights", str(tmp_path / "nope.pt"), "--out",
                                   str(tmp_path / "o")])
    assert res.exit_code == 2 and "--weights" in _text(res) and "no such checkpoint" in _text(res)
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    res = CliRunner().invoke(app, ["data", "onpolicy", "--weights", str(junk), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--weights" in _text(res) and "not a loadable checkpoint" in _text(res)
    assert not (tmp_path / "o").exists()


def test_bad_option_values_name_the_option(weights, tmp_path):
    for opt, value in (("--picks-per-object", "0"), ("--pool", "1"), ("--scene-seeds", "mine"),
                       ("--cem-samples", "1"), ("--trials", "0")):
        res = CliRunner().invoke(app, ["data", "onpolicy", "--weights", str(weights), "--out", str(tmp_path / "o"),
                                       opt, value])
        assert res.exit_code == 2 and opt in _text(res), (opt, res.output)


def test_distinct_picks_merge_poses_within_5_mm_and_10_deg():
    def rz(deg):
        a = np.deg2rad(deg)
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])

    down = np.diag([1.0, -1.0, -1.0])  # approach straight down
    R = np.stack([down, down, down @ rz(20), down @ rz(180), down @ rz(8), down])
    t = np.array([[0, 0, 0], [0.003, 0, 0], [0.003, 0, 0], [0, 0.002, 0], [0, 0, 0.004], [0.006, 0, 0]])
    # 1: 3 mm, same rotation -> same grasp; 2: 3 mm but turned 20 deg -> another; 3: the jaw turned
    # half a turn about its approach -> same; 4: 4 mm and 8 deg -> same; 5: 6 mm away -> another
    assert distinct_picks(R, t, 10) == [0, 2, 5]
    assert distinct_picks(R, t, 2) == [0, 2]
    assert distinct_picks(R, t, 10, distinct_m=0.0) == [0, 1, 2, 3, 4, 5]


def test_scene_seeds_avoid_the_generators_unless_asked(weights):
    from model.evaluator import GraspEvaluator
    from sim.onpolicy import OnPolicyConfig, onpolicy_scene_seed

    wid = GraspEvaluator.from_checkpoint(weights).weights_id
    own = OnPolicyConfig(weights=str(weights), weights_id=wid, seed=0)
    gen = OnPolicyConfig(weights=str(weights), weights_id=wid, seed=0, scene_seeds="generate")
    ours = {onpolicy_scene_seed(own, i) for i in range(600)}
    theirs = {scene_seed(s, "train", i) for s in range(3) for i in range(600)}
    assert not ours & theirs
    assert [onpolicy_scene_seed(gen, i) for i in range(5)] == [scene_seed(0, "train", i) for i in range(5)]
    with pytest.raises(ValueError, match="^weights_id:"):
        OnPolicyConfig(weights="x.pt", weights_id="random-init(seed=0)")


def test_extra_columns_are_checked(folder, tmp_path):
    out, _ = folder
    with np.load(out / "shard_00000.npz") as z:
        d = {k: z[k] for k in z.files}
    meta = json.loads(str(d["meta"]))
    arrays = {k: d[k] for k in ("scene", "instance", "position", "quaternion", "successes", "trials", "collision",
                                "sampler")}
    bad_q = d["net_q"].copy()
    bad_q[0] = 1.5
    write_shard(tmp_path, 0, list(d["specs"]), arrays, meta, extra={"net_q": bad_q, "net_c": d["net_c"]})
    (tmp_path / "manifest.json").write_text(json.dumps({"config": meta["config"], "shards": {}}))
    with pytest.raises(ShardCorrupt, match="net_q outside"):
        from sim.dataset import _read_shard

        _read_shard(tmp_path / "shard_00000.npz")
    with pytest.raises(ValueError, match="^extra:"):
        write_shard(tmp_path, 1, list(d["specs"]), arrays, meta, extra={"net_q": d["net_q"]})


def test_training_set_reads_a_generator_folder_and_an_onpolicy_folder_together(folder, tmp_path):
    from sim.trainset import GraspTrainSet
    from tests.train.conftest import make_toy_dataset

    out, _ = folder
    toy = tmp_path / "toy"
    toy.mkdir()
    cache = tmp_path / "cache"
    make_toy_dataset(toy, cache, seeds=(11,))
    a = GraspTrainSet(toy, 64, 0.1, cache_dir=cache)
    b = GraspTrainSet(out, 64, 0.1, cache_dir=cache)
    both = GraspTrainSet([toy, out], 64, 0.1, cache_dir=cache, grasps_per_crop=16, crops_per_batch=4)
    assert both.n_grasps == a.n_grasps + b.n_grasps == len(load_dataset(toy)["scene"]) + len(load_dataset(out)["scene"])
    ids = np.concatenate([both.batch(0, i).grasp_id for i in range(both.n_batches())])
    assert sorted(ids.tolist()) == list(range(both.n_grasps))
    # the on-policy folder's scenes 0 and 1 come after the toy folder's scene 0
    assert sorted(both.clouds) == [0, 1, 2] and both.scene_offsets == [0, 1]
    desc = both.describe()
    assert desc["folder"] == [str(toy), str(out)] and [f["folder"] for f in desc["folders"]] == [str(toy), str(out)]

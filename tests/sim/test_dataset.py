"""Dataset shards: generation resumes without duplicates, corruption is detected, stats are right."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sim.dataset import (GenerationConfig, ShardCorrupt, _write_manifest, code_version, generate, load_dataset,
                         stats, verify, write_shard)

TINY = dict(split="val", scenes_per_shard=1, seed=3, grasps_per_object=4, n_objects=(1, 1), n_trials=2)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    generate(GenerationConfig(n_scenes=2, **TINY), out, workers=1, progress=False)
    return out


def _arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files if k != "meta"}


def test_generation_writes_verified_shards(tiny):
    man = json.loads((tiny / "manifest.json").read_text())
    assert sorted(man["shards"]) == ["shard_00000", "shard_00001"]
    assert man["code"]["label_code_sha256"] == code_version()["label_code_sha256"]
    assert verify(tiny) == []
    d = load_dataset(tiny)
    assert sorted(d["specs"]) == [0, 1]
    assert len(d["scene"]) == man["totals"]["n_grasps"] > 0
    # a colliding grasp has no trials; a free one has all of them
    assert np.all(d["trials"][d["collision"] == 1] == 0)
    assert np.all(d["trials"][d["collision"] == 0] == 2)


def test_resume_adds_only_missing_shards_without_duplicates(tiny, tmp_path):
    import shutil

    out = tmp_path / "ds"
    shutil.copytree(tiny, out)
    before = {p.name: p.read_bytes() for p in out.glob("shard_*.npz")}
    # A killed run: shard 1 was renamed into place but the manifest never heard of it, and a
    # worker's half-written temp file is left behind.
    man = json.loads((out / "manifest.json").read_text())
    del man["shards"]["shard_00001"]
    (out / "manifest.json").write_text(json.dumps(man))
    (out / "shard_00002.1234.tmp").write_bytes(b"half a shard")
    generate(GenerationConfig(n_scenes=3, **TINY), out, workers=1, progress=False)
    after = {p.name: p.read_bytes() for p in out.glob("shard_*.npz")}
    assert sorted(after) == ["shard_00000.npz", "shard_00001.npz", "shard_00002.npz"]
    assert all(after[k] == v for k, v in before.items())  # finished shards untouched (adopted, not redone)
    assert not list(out.glob("*.tmp"))
    d = load_dataset(out)
    assert sorted(d["specs"]) == [0, 1, 2]
    per_scene = np.bincount(d["scene"])
    man = json.loads((out / "manifest.json").read_text())
    assert [man["shards"][f"shard_{i:05d}"]["n_grasps"] for i in range(3)] == per_scene.tolist()
    # a regenerated shard is identical to the original: scene seeds depend on the index only
    (out / "shard_00001.npz").unlink()
    generate(GenerationConfig(n_scenes=3, **TINY), out, workers=1, progress=False)
    again = _arrays(out / "shard_00001.npz")
    orig = _arrays(tiny / "shard_00001.npz")
    assert all(np.array_equal(again[k], orig[k]) for k in orig)


def test_resume_with_other_config_is_refused(tiny):
    with pytest.raises(ValueError, match="cfg"):
        generate(GenerationConfig(n_scenes=2, **{**TINY, "n_trials": 3}), tiny, workers=1, progress=False)


def test_corrupted_shard_is_detected(tiny, tmp_path):
    import shutil

    out = tmp_path / "bad"
    shutil.copytree(tiny, out)
    p = out / "shard_00000.npz"
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    p.write_bytes(bytes(raw))
    problems = verify(out)
    assert len(problems) == 1 and "shard_00000" in problems[0] and "sha256" in problems[0]
    with pytest.raises(ShardCorrupt, match="shard_00000"):
        load_dataset(out)
    p.write_bytes(bytes(raw[: len(raw) // 3]))  # truncated: unreadable even without the manifest hash
    with pytest.raises(ShardCorrupt, match="unreadable"):
        load_dataset(out, check=False)


def _handmade(out):
    """Four grasps with known labels: robustness 1.0, 0.4, 0 (collision), 0.6 -> 50 % positive."""
    spec = json.dumps({"seed": 0, "object_set": "pybullet", "objects": [], "camera": {}})
    arrays = {"scene": [0, 0, 0, 0], "instance": [0, 0, 0, 0], "position": np.zeros((4, 3)),
              "quaternion": np.tile([0, 0, 0, 1.0], (4, 1)), "successes": [5, 2, 0, 3], "trials": [5, 5, 0, 5],
              "collision": [0, 0, 1, 0], "sampler": [0, 0, 1, 2]}
    cfg = GenerationConfig(split="train")
    meta = {"format": "equigq-grasps/1", "shard": 0, "first_scene": 0, "n_scenes": 1, "config": cfg.identity(),
            "code": code_version(), "seconds": 2.0, "cpu_seconds": 2.0}
    entry = write_shard(out, 0, [spec], arrays, meta)
    _write_manifest(out, {"format": "equigq-grasps/1", "config": cfg.identity(), "code": code_version(),
                          "shards": {"shard_00000": entry}})


def test_stats_numbers(tmp_path):
    _handmade(tmp_path)
    s = stats(tmp_path)
    assert s["n_grasps"] == 4 and s["n_scenes"] == 1
    assert s["positive_rate@0.5"] == 0.5
    assert s["collision_rate"] == 0.25
    assert s["mean_robustness_collision_free"] == pytest.approx((1.0 + 0.4 + 0.6) / 3)
    assert s["robustness_histogram"]["counts"] == [1, 0, 0, 0, 1, 0, 1, 0, 0, 1]
    assert s["per_sampler"]["antipodal_free"]["n"] == 2
    assert s["grasps_per_cpu_second"] == 2.0


def test_stats_cli(tmp_path):
    from cli import app

    _handmade(tmp_path)
    res = CliRunner().invoke(app, ["data", "stats", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "grasps 4" in res.output and "positive rate @0.5  50.0 %" in res.output
    assert "collision rate      25.0 %" in res.output
    res = CliRunner().invoke(app, ["data", "verify", str(tmp_path)])
    assert res.exit_code == 0 and "ok" in res.output
    (tmp_path / "shard_00000.npz").write_bytes(b"garbage")
    res = CliRunner().invoke(app, ["data", "verify", str(tmp_path)])
    assert res.exit_code == 1


def test_stored_scene_re_renders_and_grasp_instances_have_points(tiny):
    from sim.dataset import render_scene, scene_grasps

    d = load_dataset(tiny)
    cloud = render_scene(d["specs"][0])
    g = scene_grasps(d, 0)
    assert len(g["instance"]) > 0
    assert set(np.unique(g["instance"])) <= set(np.unique(cloud.labels))
    # stored grasps sit near their object's points (within the hand's reach of the TCP)
    for inst, t in zip(g["instance"], g["position"]):
        pts = cloud.points[cloud.labels == inst]
        assert np.min(np.linalg.norm(pts - t, axis=1)) < 0.08


def test_generate_cli_end_to_end(tmp_path):
    from cli import app

    out = tmp_path / "cli"
    args = ["data", "generate", "--out", str(out), "--split", "val", "--scenes", "1", "--grasps-per-object", "4",
            "--trials", "2", "--max-objects", "1", "--workers", "1", "--seed", "5"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    man = json.loads((out / "manifest.json").read_text())
    assert man["totals"]["n_scenes"] == 1 and f"grasps {man['totals']['n_grasps']}" in res.output
    bad = CliRunner().invoke(app, ["data", "generate", "--out", str(out), "--split", "nope"])
    assert bad.exit_code != 0 and "split" in bad.output


def test_plot_scene_draws_every_grasp(tiny, tmp_path):
    from sim.dataset import scene_grasps
    from sim.visualize import plot_scene

    d = load_dataset(tiny)
    counts = plot_scene(d, 0, str(tmp_path / "s.png"))
    g = scene_grasps(d, 0)
    assert counts["free"] + counts["colliding"] == len(g["scene"])
    assert (tmp_path / "s.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="scene"):
        plot_scene(d, 99, str(tmp_path / "x.png"))


def test_new_folder_records_its_camera(tiny):
    from sim.world import CameraSpec

    man = json.loads((tiny / "manifest.json").read_text())
    assert man["camera"] == CameraSpec().sensor_dict()
    spec = json.loads(load_dataset(tiny)["specs"][0])
    assert CameraSpec.from_dict(spec["camera"]).sensor_dict() == man["camera"]
    with np.load(tiny / "shard_00000.npz") as z:
        assert json.loads(str(z["meta"]))["camera"] == man["camera"]


def test_resumed_folder_keeps_the_camera_its_scenes_were_rendered_with(tmp_path):
    """A data-v1 folder (320x240 specs, no camera in the manifest) resumed with this code: the new
    scenes are seen by the folder's camera, so the folder never mixes two sensors."""
    from sim.scene import SceneSpec

    v1 = {"distance": 1.0, "tilt": 0.3, "azimuth": 0.0, "target": [0.0, 0.0, 0.0], "width": 320, "height": 240,
          "fov_deg": 45.0, "near": 0.1, "far": 2.0}
    spec = json.dumps({"seed": 1, "object_set": "pybullet", "objects": [], "camera": v1})
    arrays = {"scene": [], "instance": [], "position": np.zeros((0, 3)), "quaternion": np.zeros((0, 4)),
              "successes": [], "trials": [], "collision": [], "sampler": []}
    cfg = GenerationConfig(n_scenes=1, **TINY)
    meta = {"format": "equigq-grasps/1", "shard": 0, "first_scene": 0, "n_scenes": 1, "config": cfg.identity(),
            "code": code_version(), "seconds": 1.0, "cpu_seconds": 1.0}
    entry = write_shard(tmp_path, 0, [spec], arrays, meta)
    _write_manifest(tmp_path, {"format": "equigq-grasps/1", "config": cfg.identity(), "code": code_version(),
                               "shards": {"shard_00000": entry}})
    man = generate(GenerationConfig(n_scenes=2, **TINY), tmp_path, workers=1, progress=False)
    assert (man["camera"]["width"], man["camera"]["height"], man["camera"]["fov_deg"]) == (320, 240, 45.0)
    new = SceneSpec.from_json(load_dataset(tmp_path)["specs"][1]).camera
    assert new.sensor_dict() == man["camera"]
    assert stats(tmp_path)["camera"] == man["camera"]


# -- the sampler mix (issue 12 item 3) ---------------------------------------------------------------
V2 = dict(split="val", scenes_per_shard=1, seed=4, grasps_per_object=20, n_objects=(1, 2), n_trials=2,
          early_stop=1, mix="v2")


@pytest.fixture(scope="module")
def tiny_v2(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_v2")
    generate(GenerationConfig(n_scenes=2, **V2), out, workers=1, progress=False)
    return out


def test_v2_folder_records_its_mix_and_resumes_without_duplicates(tiny_v2, tmp_path):
    import shutil

    from sim.grasps import Sampler, mix_record

    man = json.loads((tiny_v2 / "manifest.json").read_text())
    assert man["config"]["mix"] == "v2" and man["mix"] == mix_record("v2")
    with np.load(tiny_v2 / "shard_00000.npz") as z:
        meta = json.loads(str(z["meta"]))
    assert meta["config"]["mix"] == "v2" and meta["mix"] == mix_record("v2")
    d0 = load_dataset(tiny_v2)
    assert set(np.unique(d0["sampler"])) - {0, 1, 2}, "no near-miss or CEM-shaped grasp was stored"
    assert d0["sampler"].max() <= max(Sampler)

    out = tmp_path / "v2"
    shutil.copytree(tiny_v2, out)
    generate(GenerationConfig(n_scenes=3, **V2), out, workers=1, progress=False)
    assert verify(out) == []
    d = load_dataset(out)
    assert sorted(d["specs"]) == [0, 1, 2]
    old = d["scene"] <= 1
    for k in ("scene", "instance", "position", "quaternion", "successes", "trials", "collision", "sampler"):
        assert np.array_equal(d[k][old], d0[k]), k  # scenes 0-1 unchanged
    assert (d["scene"] == 2).sum() > 0
    # no grasp twice: every (scene, instance, pose) is unique
    key = np.concatenate([d["scene"][:, None], d["instance"][:, None], d["position"], d["quaternion"]], axis=1)
    assert len(np.unique(key, axis=0)) == len(key)
    man = json.loads((out / "manifest.json").read_text())
    assert [man["shards"][f"shard_{i:05d}"]["n_grasps"] for i in range(3)] == np.bincount(d["scene"]).tolist()


def test_resume_with_another_mix_is_refused(tiny, tiny_v2):
    with pytest.raises(ValueError, match="cfg.*differs in mix"):
        generate(GenerationConfig(n_scenes=2, **{**V2, "mix": "paper"}), tiny_v2, workers=1, progress=False)
    with pytest.raises(ValueError, match="cfg.*differs in mix"):
        generate(GenerationConfig(n_scenes=2, **TINY, mix="v2"), tiny, workers=1, progress=False)


def test_folder_from_before_the_mix_setting_resumes_as_paper(tiny, tmp_path):
    import shutil

    out = tmp_path / "v1"
    shutil.copytree(tiny, out)
    man = json.loads((out / "manifest.json").read_text())
    del man["config"]["mix"]
    del man["mix"]
    (out / "manifest.json").write_text(json.dumps(man))
    before = {p.name: p.read_bytes() for p in out.glob("shard_*.npz")}
    man = generate(GenerationConfig(n_scenes=2, **TINY), out, workers=1, progress=False)
    assert {p.name: p.read_bytes() for p in out.glob("shard_*.npz")} == before  # nothing redone
    assert man["config"]["mix"] == "paper" and man["mix"]["name"] == "paper"
    with pytest.raises(ValueError, match="mix"):
        generate(GenerationConfig(n_scenes=2, **TINY, mix="v2"), out, workers=1, progress=False)


def test_label_protocol_is_part_of_the_identity(tiny, tmp_path):
    """A folder labelled with the full protocol cannot be extended with the fast one (and a folder
    from before the setting reads as full); the fast protocol's shards record it and stop early
    where its checkpoints say."""
    import shutil

    with pytest.raises(ValueError, match="cfg.*differs in label"):
        generate(GenerationConfig(n_scenes=2, **TINY, label="fast"), tiny, workers=1, progress=False)
    out = tmp_path / "old"
    shutil.copytree(tiny, out)
    man = json.loads((out / "manifest.json").read_text())
    del man["config"]["label"]
    (out / "manifest.json").write_text(json.dumps(man))
    before = {p.name: p.read_bytes() for p in out.glob("shard_*.npz")}
    man = generate(GenerationConfig(n_scenes=2, **TINY), out, workers=1, progress=False)
    assert {p.name: p.read_bytes() for p in out.glob("shard_*.npz")} == before and man["config"]["label"] == "full"
    fast = tmp_path / "fast"
    generate(GenerationConfig(n_scenes=1, **{**TINY, "n_trials": 12}, early_stop=5, label="fast"), fast, workers=1,
             progress=False)
    with np.load(fast / "shard_00000.npz") as z:
        meta = json.loads(str(z["meta"]))
        trials, succ, col = z["trials"], z["successes"], z["collision"]
    assert meta["protocol"]["name"] == "fast" and meta["protocol"]["freeze_distance"] == 0.05
    assert set(trials[col == 0].tolist()) <= {5, 10, 12}
    assert stats(fast)["label"] == "fast"


@pytest.mark.parametrize("field, value", [("mix", "v3"), ("mix", None), ("label", "quick"), ("object_set", "no-such-set"),
                                          ("n_objects", (3, 1)), ("n_objects", (0, 2)), ("seed", -1),
                                          ("scenes_per_shard", 0), ("early_stop", 99), ("split", "dev"),
                                          ("grasps_per_object", 2.5), ("n_trials", 0)])
def test_bad_config_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}:"):
        GenerationConfig(**{field: value})


def test_config_accepts_every_object_set_and_mix():
    from sim.grasps import MIXES
    from sim.objects import SET_NAMES

    for name in SET_NAMES:
        for mix in MIXES:
            assert GenerationConfig(object_set=name, mix=mix).identity()["mix"] == mix


def test_stats_report_every_sampler_code(tmp_path):
    from sim.dataset import _MAX_SAMPLER, format_stats
    from sim.grasps import Sampler

    assert _MAX_SAMPLER == max(Sampler)
    codes = list(range(len(Sampler)))
    n = len(codes)
    spec = json.dumps({"seed": 0, "object_set": "pybullet", "objects": [], "camera": {}})
    arrays = {"scene": [0] * n, "instance": [0] * n, "position": np.zeros((n, 3)),
              "quaternion": np.tile([0, 0, 0, 1.0], (n, 1)), "successes": [5] * n, "trials": [5] * n,
              "collision": [0] * n, "sampler": codes}
    arrays["successes"][Sampler.NEAR_SIDEWAYS] = 0
    arrays["collision"][Sampler.NEAR_TABLE], arrays["successes"][Sampler.NEAR_TABLE] = 1, 0
    arrays["trials"][Sampler.NEAR_TABLE] = 0
    cfg = GenerationConfig(split="train", mix="v2")
    meta = {"format": "equigq-grasps/1", "shard": 0, "first_scene": 0, "n_scenes": 1, "config": cfg.identity(),
            "code": code_version(), "seconds": 1.0, "cpu_seconds": 1.0}
    entry = write_shard(tmp_path, 0, [spec], arrays, meta)
    _write_manifest(tmp_path, {"format": "equigq-grasps/1", "config": cfg.identity(), "code": code_version(),
                               "shards": {"shard_00000": entry}})
    s = stats(tmp_path)
    per = s["per_sampler"]
    assert set(per) == {k.name.lower() for k in Sampler} and s["mix"]["name"] == "v2"
    assert per["near_sideways"] == {"code": 5, "n": 1, "share": 1 / n, "collision_rate": 0.0, "positive_rate": 0.0}
    assert per["near_table"]["collision_rate"] == 1.0 and per["cem_gaussian"]["positive_rate"] == 1.0
    # a spec without its objects listed: every grasp counts for the folder's own object set
    assert s["per_object_set"] == {"pybullet": {"n": n, "n_unique_objects": 1, "positive_rate": (n - 2) / n,
                                                "collision_rate": 1 / n, "positive_rate_collision_free": (n - 2) / (n - 1)}}
    text = format_stats(s)
    for k in Sampler:
        assert k.name.lower() in text
    assert "mix v2" in text and "share 10.0 % / 5 %" in text  # near_sideways: 1 of 10, the mix's 5 %
    assert "planner_pick    n=1       share 10.0 % / -" in text  # a code no mix draws
    # a code beyond the known ones is corrupt
    arrays["sampler"] = [0] * (n - 1) + [_MAX_SAMPLER + 1]
    write_shard(tmp_path, 0, [spec], arrays, meta)
    with pytest.raises(ShardCorrupt, match="out of range"):
        load_dataset(tmp_path, check=False)


def test_generate_cli_takes_mix_and_the_mixed_set(tmp_path):
    from cli import app

    out = tmp_path / "cli_v2"
    args = ["data", "generate", "--out", str(out), "--split", "val", "--scenes", "1", "--grasps-per-object", "20",
            "--trials", "1", "--max-objects", "1", "--workers", "1", "--seed", "2", "--object-set", "mixed",
            "--mix", "v2"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["object_set"] == "mixed" and man["config"]["mix"] == "v2"
    assert "mix v2" in res.output and "cem_gaussian" in res.output
    bad = CliRunner().invoke(app, ["data", "generate", "--out", str(tmp_path / "x"), "--mix", "v3"])
    assert bad.exit_code != 0 and "mix" in bad.output

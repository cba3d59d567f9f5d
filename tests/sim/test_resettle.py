"""``sim.resettle``: a copy of a dataset whose scenes are all at rest; a scene that rolls on is made
again from the same draws with ``settle="rest"``, a scene at rest is copied byte for byte, and the
source is kept."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from sim.dataset import GenerationConfig, generate, load_dataset, verify


def _sha(p) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    """Two isolated household val scenes, one per shard: scene 0 (an object that rocks on for
    1.6 mm in 0.25 s under the v1 settle) and scene 1 (a powdered-sugar box, 0.08 mm)."""
    out = tmp_path_factory.mktemp("src")
    cfg = GenerationConfig(split="val", n_scenes=2, scenes_per_shard=1, object_set="household", n_objects=(1, 1),
                           grasps_per_object=4, n_trials=2, label="fast")
    generate(cfg, out, workers=1, progress=False)
    return out


def test_resettle_regenerates_the_moving_scene_and_copies_the_one_at_rest(src, tmp_path):
    from sim.resettle import resettle, shard_drift
    from sim.scene import REST_TOL, SceneSpec

    before = {p.name: _sha(p) for p in src.iterdir()}
    d0, d1 = shard_drift(src / "shard_00000.npz")[0], shard_drift(src / "shard_00001.npz")[0]
    assert d0 > 1e-3 and d1 < REST_TOL  # the premise: one scene rolls on, the other is still

    dst = tmp_path / "dst"
    calls = []
    res = resettle(src, dst, progress=lambda *a: calls.append(a))
    assert res["shards"] == res["of"] == 2 and res["regenerated"] == 1 and res["still_moving_after"] == 0
    assert calls[-1] == (2, 2, 1)
    assert _sha(dst / "shard_00001.npz") == before["shard_00001.npz"]  # copied
    assert _sha(dst / "shard_00000.npz") != before["shard_00000.npz"]
    assert {p.name: _sha(p) for p in src.iterdir()} == before  # the source is kept

    man = json.loads((dst / "manifest.json").read_text())
    assert man["config"]["settle"] == "rest" and man["resettle"]["from"] == str(src)
    assert man["resettle"]["counts"]["shard_00000"]["regenerated"] is True
    assert man["resettle"]["counts"]["shard_00001"] == {"drift_m": [pytest.approx(d1)], "regenerated": False}
    assert verify(dst) == []
    a, b = load_dataset(src), load_dataset(dst)
    old, new = SceneSpec.from_json(a["specs"][0]), SceneSpec.from_json(b["specs"][0])
    # the same draws (seed, object, camera), settled further: it now stays put
    assert new.seed == old.seed and new.camera == old.camera
    assert [o.object_id for o in new.objects] == [o.object_id for o in old.objects]
    assert shard_drift(dst / "shard_00000.npz")[0] <= REST_TOL
    assert man["resettle"]["counts"]["shard_00000"]["drift_after_m"][0] <= REST_TOL
    # the regenerated shard holds labelled candidates of that scene, as the generator writes them
    rows = b["scene"] == 0
    assert rows.sum() > 0 and np.all(b["trials"][rows & (b["collision"] == 0)] > 0)
    assert res["grasps_after"] == int(rows.sum()) and res["grasps_before"] == int((a["scene"] == 0).sum())

    assert resettle(src, dst) == res  # resumed: nothing left to do, same counts


def test_resettle_refuses_bad_arguments(src, tmp_path):
    from sim.resettle import resettle

    with pytest.raises(ValueError, match="dst"):
        resettle(src, src)
    with pytest.raises(ValueError, match="workers"):
        resettle(src, tmp_path / "w", workers=0)
    with pytest.raises(ValueError, match="src"):
        resettle(tmp_path / "nothing", tmp_path / "x")
    rest = tmp_path / "rest"
    resettle(src, rest)
    with pytest.raises(ValueError, match="src: .* settled 'rest' already"):
        resettle(rest, tmp_path / "again")
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({**json.loads((rest / "manifest.json").read_text()),
                                                     "resettle": {"from": "elsewhere"}}))
    with pytest.raises(ValueError, match="dst: .* 'elsewhere'"):
        resettle(src, other)
    with pytest.raises(ValueError, match="settle"):
        GenerationConfig(settle="still")

"""The planning-latency benchmark runs end to end on a tiny budget and reports what it measured."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bench.plan import bench_scene, main


def test_bench_scene_has_the_objects_it_says():
    pts, labels, cents = bench_scene(5, seed=1)
    assert pts.dtype == np.float32 and len(pts) == len(labels)
    assert sorted(set(labels.tolist())) == [-1, 0, 1, 2, 3, 4]
    for i in range(5):
        np.testing.assert_allclose(cents[i], pts[labels == i].mean(0), atol=1e-5)
        assert cents[i][2] > 0.02  # above the table


def test_plan_bench_smoke(tmp_path):
    out = tmp_path / "plan"
    res = main(configs=("equigqnet", "early_fusion_c"), n_q=(1, 2), n_g=(8,), iterations=1, samples=8,
               seeds_per_crop=8, slow_seeds=4, slow_iterations=0, slow_samples=2, slow_ng=4, out=out, quiet=True)
    assert out.with_suffix(".png").stat().st_size > 10_000
    assert json.loads(out.with_suffix(".json").read_text())["reference"] == "equigqnet"
    rows = {(r["part"], r["config"], r["x"]): r for r in res["rows"]}
    assert len(rows) == 6
    a_fast, a_slow = rows[("a", "equigqnet", 2)], rows[("a", "early_fusion_c", 2)]
    assert a_fast["mode"] == "measured" and a_slow["mode"] == "extrap."
    # The slow path stands for as many evaluations as the reference ran, though it ran fewer.
    assert a_slow["evaluations"] == a_fast["evaluations"] and a_slow["measured_evaluations"] == 2 * 4
    assert a_fast["total_p50"] >= a_fast["encode_s"] + a_fast["score_s"]
    assert "EXTRAPOLATED" in res["markdown"] and "threads" in res["markdown"]
    assert res["speedup_at_nq"]["n_q"] == 2 and res["speedup_at_nq"]["early_fusion_c"] > 0


def test_plan_bench_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="config"):
        main(configs=("nope",), out=tmp_path / "x", quiet=True)
    with pytest.raises(ValueError, match="n_q"):
        main(n_q=(0,), out=tmp_path / "x", quiet=True)

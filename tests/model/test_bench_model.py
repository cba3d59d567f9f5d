"""`equigq bench model` times the checkpoint the service serves, not the paper's configuration."""
from __future__ import annotations

import pytest

from model import GraspEvaluator
from model.config import get_config


def test_bench_model_times_the_given_checkpoints_config(tmp_path):
    from bench.model import main

    small = dict(n_points=128, k=8)
    pooled = GraspEvaluator.load(config=get_config("equigqnet", pool_k=16, **small), random_init=True, seed=1)
    full = GraspEvaluator.load(config=get_config("equigqnet", **small), random_init=True, seed=1)
    res, ids = {}, {}
    for name, ev in (("pooled", pooled), ("full", full)):
        path = ev.save(tmp_path / f"{name}.pt")
        ids[name] = GraspEvaluator.from_checkpoint(path).weights_id
        res[name] = main(sizes=(4,), precisions=("fp32",), repeats=1, reencode_max_poses=1, weights=str(path),
                         out=str(tmp_path / f"{name}.json"))
    assert res["pooled"]["machine"]["pool_k"] == 16 and res["pooled"]["machine"]["n_points"] == 128
    assert res["pooled"]["machine"]["weights_id"] == ids["pooled"] != ids["full"]
    # the per-grasp chain runs on 16 of 128 points: the score FLOPs fall by about 8x, the encode does not
    f_pool, f_full = res["pooled"]["flops_per_pose"]["fp32"], res["full"]["flops_per_pose"]["fp32"]
    assert 5 < f_full["score"] / f_pool["score"] < 9
    assert f_full["encode"] == f_pool["encode"]
    row = res["pooled"]["rows"][0]
    assert row["M"] == 4 and row["score_ms_p50"] > 0 and 0 < row["pct_of_gemm_peak"] < 100


def test_bench_model_names_a_missing_or_foreign_checkpoint(tmp_path):
    from bench.model import main

    with pytest.raises(ValueError, match="path_or_name"):
        main(sizes=(1,), precisions=("fp32",), weights="no/such/file.pt")
    light = GraspEvaluator.load(config="pointnetgpd_light", random_init=True).save(tmp_path / "light.pt")
    with pytest.raises(ValueError, match="weights: .*pointnetgpd_light"):
        main(sizes=(1,), precisions=("fp32",), weights=str(light))

"""`bench.service.main` runs end to end (tiny model, few poses) and reports every mode."""
from __future__ import annotations

import json


def test_bench_service_smoke(tiny_weights, tmp_path):
    from bench.service import main

    out = tmp_path / "service.json"
    res = main(poses=8, points=3000, repeats=1, warmup=0, weights=str(tiny_weights), out=str(out), quiet=True,
               plan_crops=2)
    modes = res["modes"]
    assert set(modes) == {"score_inproc", "score_binary", "score_json", "encode_inproc", "encode_binary",
                          "encode_json", "plan_inproc", "plan_binary"}
    # the same seeded plan on both sides: the same network evaluations, so the wall times compare
    assert modes["plan_inproc"]["evaluations"] == modes["plan_binary"]["evaluations"]
    assert modes["plan_binary"]["evaluations"][0] > 256 and modes["plan_binary"]["n_crops"] == 2
    for name in ("score_binary", "score_json", "encode_binary", "encode_json", "plan_binary"):
        assert modes[name]["p50_ms"] > 0 and "overhead_pct" in modes[name] and modes[name]["transport_p50_ms"] > 0
        assert modes[name]["transport_vs_compute_pct"] > 0
    plan = modes["plan_binary"]
    assert len(plan["ratios"]) == 1 and plan["ratios"][0] > 0
    assert abs(plan["paired_overhead_pct"] - 100 * (plan["ratios"][0] - 1)) < 1e-9
    assert res["machine"]["n_poses"] == 8 and res["machine"]["torch"]
    assert json.loads(out.read_text())["modes"]["score_inproc"]["n"] == 1


def test_paired_overhead_reads_the_per_pair_ratio_through_a_drift():
    """A machine that runs 2x slower in the second half, SDK = in-process x 1.05 in every pair plus
    one 30 % outlier: the paired median reads +5 %, its interval holds it, the minima read +5 %."""
    from bench.service import _paired_overhead

    inproc = [1000.0] * 6 + [2000.0] * 7
    http = [x * 1.05 for x in inproc]
    http[3] = 1300.0
    st = _paired_overhead(http, inproc)
    assert abs(st["paired_overhead_pct"] - 5.0) < 1e-6
    lo, hi = st["paired_overhead_ci90_pct"]
    assert lo <= 5.0 + 1e-6 <= hi + 2e-6 and hi < 30
    assert abs(st["min_overhead_pct"] - 5.0) < 1e-6
    assert len(st["ratios"]) == 13 and max(st["ratios"]) == 1.3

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
    assert res["machine"]["n_poses"] == 8 and res["machine"]["torch"]
    assert json.loads(out.read_text())["modes"]["score_inproc"]["n"] == 1

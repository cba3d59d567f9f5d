"""`bench.service.main` runs end to end (tiny model, few poses) and reports every mode."""
from __future__ import annotations

import json


def test_bench_service_smoke(tiny_weights, tmp_path):
    from bench.service import main

    out = tmp_path / "service.json"
    res = main(poses=8, points=3000, repeats=1, warmup=0, weights=str(tiny_weights), out=str(out), quiet=True)
    modes = res["modes"]
    assert set(modes) == {"score_inproc", "score_binary", "score_json", "encode_inproc", "encode_binary",
                          "encode_json"}
    for name in ("score_binary", "score_json", "encode_binary", "encode_json"):
        assert modes[name]["p50_ms"] > 0 and "overhead_pct" in modes[name] and modes[name]["transport_p50_ms"] > 0
        assert modes[name]["transport_vs_compute_pct"] > 0
    assert res["machine"]["n_poses"] == 8 and res["machine"]["torch"]
    assert json.loads(out.read_text())["modes"]["score_inproc"]["n"] == 1

"""`bench.scale.main` (``equigq bench service --replicas``) end to end: two real replicas on a real
Redis, robots alternating replicas call by call (tiny model, a few seconds)."""
from __future__ import annotations

import json
import shutil

import pytest

pytest.importorskip("redis", reason="the Redis store needs the 'redis' package: pip install '.[scale]'")
if shutil.which("redis-server") is None:
    pytest.skip("redis-server not installed (make os-deps installs Debian's redis-server)", allow_module_level=True)


def test_scale_bench_two_replicas(tiny_weights, tmp_path):
    from bench.scale import main

    out = tmp_path / "scale.json"
    res = main(replicas=(2,), robots=3, duration_s=3.0, warmup_s=0.5, scores=2, poses=16,
               weights=str(tiny_weights), batching=False, out=str(out), quiet=True)
    (run,) = res["runs"]
    assert run["replicas"] == 2 and run["errors"] == 0, run["error_examples"]
    assert run["picks"] >= 3
    for k in ("encode", "score", "plan", "delete"):
        e = run["endpoints"][k]
        assert 0 < e["p50_ms"] <= e["p95_ms"]
    assert run["endpoints"]["score"]["n"] == 2 * run["picks"]
    st = res["store"]
    assert st["session_bytes"] > 10_000 and st["blob_bytes"] > 0 and st["redis_memory_usage_bytes"] >= st["blob_bytes"]
    # a Redis round trip costs more than a dict lookup, and a miss (transfer + decode) more than a hit
    assert st["memory_get"]["p50_us"] < st["redis_get_hit"]["p50_us"] < st["redis_get_miss"]["p50_us"]
    assert json.loads(out.read_text())["runs"][0]["picks"] == run["picks"]


def test_replicas_option_validated():
    from typer.testing import CliRunner

    from cli import app

    r = CliRunner().invoke(app, ["bench", "service", "--replicas", "0,2"])
    assert r.exit_code != 0 and "--replicas" in r.output

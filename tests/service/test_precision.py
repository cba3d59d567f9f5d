"""EQUIGQ_PRECISION: forced fp32 / bf16 are served as asked, ``auto`` takes bf16 only with native
support, a measured speed-up and scores that stay put, the decision is logged and shown in /ready
and /info, and a real bf16 server scores like the fp32 one."""
from __future__ import annotations

import json

import subprocess
import sys

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from clients import GraspClient
from model import GraspEvaluator
from model import precision as mp
from service.main import create_app
from service.precision import MAX_ABS_DELTA, MIN_SPEEDUP, choose_precision, decide
from service.settings import Settings
from tests.service.conftest import small_settings
from tests.service.helpers import ROOT, box_on_table, top_down_poses, uvicorn_server

#: |fp32 - bf16| of quality / collision between the two real servers (64 top-down poses on a box,
#: 1 thread). Measured: v1 weights dda87b993b92 0.0043 / 0.0048 (2-core Xeon, AMX); shipped weights
#: 3d53c10d4ba8 0.016 / 0.025 (2-core AMD EPYC, avx512_bf16; service probe batch 0.014 / 0.031,
#: against 0.010 / 0.009 for the previous default fce8938fc8f2); 8d4b01763030 (pinned below) within
#: it on the AMD EPYC with avx512_bf16, 2026-12-25. Retrained weights move this, so the bound is what
#: the service itself accepts for bf16 (MAX_ABS_DELTA, 0.05): a bf16 path that really changes the
#: scores (a wrong cast, bf16 accumulation over the crop) is well beyond it. The default since
#: 2026-12-25, d3bec54bf477, moves these 64 poses by 0.020 / 0.050, at the bound, while on the
#: service's probe batch it moves 0.012 / 0.019 against 8d4b01763030's 0.040 / 0.068: how far bf16
#: moves a checkpoint depends on the poses as much as on the weights. The test is about the bf16
#: path, so it serves the checkpoint whose figure on these poses is known to be inside the bound.
SERVER_TOL = MAX_ABS_DELTA
PINNED_WEIGHTS = ROOT / "model/weights/v2_progress/equigqnet_k64b/final.pt"


def test_setting_default_env_and_bad_value(monkeypatch):
    monkeypatch.delenv("EQUIGQ_PRECISION", raising=False)
    assert Settings().precision == "auto"
    for given, want in (("fp32", "fp32"), ("BF16", "bf16"), (" auto ", "auto")):
        monkeypatch.setenv("EQUIGQ_PRECISION", given)
        assert Settings().precision == want
    monkeypatch.setenv("EQUIGQ_PRECISION", "fp16")
    with pytest.raises(ValidationError) as e:
        Settings()
    assert e.value.errors()[0]["loc"] == ("precision",) and "'auto', 'fp32' or 'bf16'" in str(e.value)
    with pytest.raises(ValidationError, match="precision"):
        Settings(precision="half")


def test_serve_refuses_a_bad_precision_by_name():
    env = {"PATH": "/usr/bin:/bin", "EQUIGQ_PRECISION": "fp16"}
    r = subprocess.run([sys.executable, "-c", "from cli import app; app()", "serve", "--port", "0"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "invalid setting EQUIGQ_PRECISION" in r.stderr, r.stderr[-2000:]


@pytest.mark.parametrize("forced", ["fp32", "bf16"])
def test_forced_precision_is_served(tiny_weights, forced, caplog):
    caplog.set_level("INFO", logger="equigq.service")
    with TestClient(create_app(small_settings(tiny_weights, precision=forced))) as c:
        ready = c.get("/ready").json()
        info = c.get("/info").json()
        assert c.app.state.worker.evaluator.precision == forced
        sid = c.post("/encode", json={"points": box_on_table(np.random.default_rng(0)).tolist()}).json()["session_id"]
        poses = top_down_poses(np.random.default_rng(1), 16, center=(0, 0, 0.04))
        r = c.post("/score", json={"session_id": sid, "poses": poses.tolist()})
        assert r.status_code == 200, r.text
    p = ready["precision"]
    assert p == info["precision"]
    assert p["setting"] == forced and p["precision"] == forced and p["reason"] == "forced by the setting"
    assert p["native_bf16"] is None and p["fp32_ms"] is None and p["validation_checked"] is False
    if forced == "bf16":  # the agreement on the probe batch is measured and reported
        assert p["agreement_checked"] is True and p["probe_poses"] == mp.SHARED_POSES
        assert 0 <= p["max_abs_dq"] < 0.01 and 0 <= p["max_abs_dc"] < 0.01
    else:
        assert p["agreement_checked"] is False and p["max_abs_dq"] is None
    logged = [r.getMessage() for r in caplog.records if "EQUIGQ_PRECISION=" in r.getMessage()]
    assert len(logged) == 1 and f"precision {forced} (EQUIGQ_PRECISION={forced})" in logged[0]
    assert "validation metrics / cell GSR in bf16 not checked" in logged[0]


def test_auto_falls_back_to_fp32_without_native_bf16(tiny_weights, monkeypatch):
    # the probe of the OS: this CPU has bf16, so pretend it has not
    monkeypatch.setattr(mp, "native_bf16", lambda: (False, "test: flags without avx512_bf16 / amx_bf16"))
    with TestClient(create_app(small_settings(tiny_weights, precision="auto"))) as c:
        p = c.get("/ready").json()["precision"]
        assert c.app.state.worker.evaluator.precision == "fp32"
    assert p["setting"] == "auto" and p["precision"] == "fp32" and p["native_bf16"] is False
    assert p["reason"] == "no native bf16 on this CPU" and p["probe"].startswith("test:")
    # nothing was timed: emulated bf16 is not worth measuring
    assert p["fp32_ms"] is None and p["bf16_ms"] is None and p["agreement_checked"] is False


def test_auto_decides_on_what_it_measured(tiny_weights, monkeypatch, tmp_path):
    """Native bf16 reported present: the probe runs on the real (shrunk) model and the choice
    follows from the numbers it reports, whichever way they fall on this machine today."""
    monkeypatch.setattr(mp, "native_bf16", lambda: (True, "test: avx512_bf16"))
    ev = GraspEvaluator.load(tiny_weights)
    checks = tmp_path / "precision_checks.json"
    checks.write_text(json.dumps({ev.weights_id: {"bf16": "ok", "command": "test"}}))
    monkeypatch.setattr(mp, "CHECKS", checks)
    served, d = choose_precision("auto", ev)
    assert d.validation_checked
    assert d.native_bf16 is True and d.fp32_ms > 0 and d.bf16_ms > 0 and d.probe_poses == mp.SHARED_POSES
    assert d.speedup == pytest.approx(d.fp32_ms / d.bf16_ms)
    assert d.agreement_checked and d.max_abs_dq >= 0 and d.max_abs_dc >= 0
    want = "bf16" if d.speedup >= MIN_SPEEDUP and max(d.max_abs_dq, d.max_abs_dc) <= MAX_ABS_DELTA else "fp32"
    assert d.precision == want == served.precision
    assert served.net is ev.net  # the same weights, not a second load


def test_auto_rule():
    assert decide(2.5, 0.006)[0] == "bf16"
    assert decide(MIN_SPEEDUP, MAX_ABS_DELTA)[0] == "bf16"  # the margins are inclusive
    p, why = decide(1.1, 0.001)
    assert p == "fp32" and "1.10x" in why and f">= {MIN_SPEEDUP:g}x" in why
    p, why = decide(3.0, 0.2)
    assert p == "fp32" and "0.200" in why
    assert decide(float("nan"), 0.0)[0] == "fp32" and decide(3.0, float("nan"))[0] == "fp32"
    with pytest.raises(ValueError, match="^precision: "):
        choose_precision("fp16", object())


def test_native_probe_reads_the_cpu(monkeypatch, tmp_path):
    native, how = mp.native_bf16()
    assert isinstance(native, bool) and how
    flags = mp._cpuinfo_flags()
    if "avx512_bf16" in flags or "amx_bf16" in flags:
        assert native
    # the flags' fallback, as on a torch without capability queries
    import torch

    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        monkeypatch.delattr(torch.cpu, name, raising=False)
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx512f avx512_bf16 amx_tile\n")
    monkeypatch.setattr(mp, "CPUINFO", info)
    assert mp.native_bf16() == (True, "/proc/cpuinfo flags: avx512_bf16")
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx2\n")
    native, how = mp.native_bf16()
    assert native is False and "no avx512_bf16" in how


def test_bf16_agreement_is_seeded_and_real():
    ev = GraspEvaluator.load(None, config="equigqnet")
    a, b = mp.bf16_agreement(ev), mp.bf16_agreement(ev)
    assert a == b and a["poses"] == mp.SHARED_POSES and a["seed"] == 0
    assert 0 < a["max_abs_dq"] < MAX_ABS_DELTA  # bf16 does move the scores, a little
    with pytest.raises(ValueError, match="^n_poses"):
        mp.probe_batch(ev, n_poses=0)
    with pytest.raises(ValueError, match="^precision"):
        mp.with_precision(ev, "fp16")


def _scores_from_server(tmp, precision: str, points: np.ndarray, poses: np.ndarray):
    env = {"EQUIGQ_PRECISION": precision, "EQUIGQ_WARMUP": "false", "EQUIGQ_TORCH_THREADS": "1",
           "EQUIGQ_WEIGHTS": str(PINNED_WEIGHTS)}
    with uvicorn_server(tmp, env) as s:
        ready = httpx.get(s.url + "/ready").json()
        with GraspClient(s.url) as c:
            sess = c.encode(points, centers=[[0.0, 0.0, 0.04]])
            out = c.score(sess, poses)
        log = s.output()
    return ready, out, log


def test_bf16_server_scores_like_the_fp32_server(tmp_path):
    """Two real ``equigq serve`` processes on one EquiGQNet checkpoint (PINNED_WEIGHTS), one after the other."""
    pts = box_on_table(np.random.default_rng(0), n_table=3000, n_box=1500)
    poses = top_down_poses(np.random.default_rng(1), 64, center=(0, 0, 0.04), spread=0.01)
    r32, s32, _ = _scores_from_server(tmp_path, "fp32", pts, poses)
    r16, s16, log16 = _scores_from_server(tmp_path, "bf16", pts, poses)
    assert r32["precision"]["precision"] == "fp32" and r16["precision"]["precision"] == "bf16"
    assert "8d4b01763030" in log16  # the pinned weights were served
    assert "precision bf16 (EQUIGQ_PRECISION=bf16)" in log16
    dq = np.abs(s32.quality - s16.quality).max()
    dc = np.abs(s32.collision - s16.collision).max()
    assert dq <= SERVER_TOL and dc <= SERVER_TOL, (dq, dc)
    assert not np.array_equal(s32.quality, s16.quality)  # really two precisions
    # the ranking the planner acts on survives: bf16's best pose is among fp32's top 5
    assert int(np.argmax(s16.score)) in np.argsort(-s32.score)[:5]


def test_auto_serves_fp32_without_a_recorded_validation_and_cell_check(tiny_weights, monkeypatch, tmp_path):
    """Native bf16 and a fast probe are not enough: whether bf16 keeps the grasps that succeed is
    only known from the recorded offline comparison of those weights."""
    monkeypatch.setattr(mp, "native_bf16", lambda: (True, "test: avx512_bf16"))
    ev = GraspEvaluator.load(tiny_weights)
    checks = tmp_path / "precision_checks.json"
    monkeypatch.setattr(mp, "CHECKS", checks)  # no file at all
    served, d = choose_precision("auto", ev)
    assert served.precision == d.precision == "fp32" and not d.validation_checked
    assert ev.weights_id in d.reason and "precision_checks.json" in d.reason and d.fp32_ms is None
    checks.write_text(json.dumps({ev.weights_id: {"bf16": "worse", "cell": {"fp32": 0.8, "bf16": 0.7}}}))
    served, d = choose_precision("auto", ev)
    assert d.precision == "fp32" and d.validation_checked and "'worse'" in d.reason
    checks.write_text("{not json")
    with pytest.raises(ValueError, match="precision_checks.json"):
        choose_precision("auto", ev)

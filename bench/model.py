"""`equigq bench model`: encode-once scoring against re-encoding and late fusion.

For M poses on one crop it times
* ``score``          -- EquiGQNet: rotate cached features, MAF, heads;
* ``score_reencode`` -- the early-fusion computation with the same weights (rotate the crop into
  every grasp frame and encode again). It is slow, so for large M it runs a subset of poses and
  scales linearly (the cost is per pose by construction); the table says so;
* late fusion        -- the GraspGen-style discriminator (shared embedding + pose MLP);
for the served EquiGQNet checkpoint (``model/weights/equigqnet.pt`` unless ``weights`` names
another): its config (points per crop, ``pool_k``) sets the cost, so timing a random
initialisation of the paper's config would time a network the service does not run. In fp32 and
bf16 it counts FLOPs per pose of each path (torch's FlopCounterMode) and reports the MAF hot
path's GFLOP/s next to this machine's measured GEMM peak.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bench.common import gemm_peak, machine, markdown_table, timeit

__all__ = ["main"]


def _cloud(n: int, rng: np.random.Generator) -> np.ndarray:
    """A 20k-point, mug-sized test surface (the shape does not change the cost)."""
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-0.05, 0.05, n)
    r = 0.04 + 0.01 * np.sin(3 * th)
    return np.stack([r * np.cos(th), r * np.sin(th), z], 1).astype(np.float32)


def _flops(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def _where_time_goes(ev, enc, R, t) -> list[tuple[str, float]]:
    """Self-CPU share of the top operators of the scoring path (torch.profiler)."""
    from torch.profiler import profile

    with profile() as p:
        ev.score(enc, R, t)
    ev_ = sorted(p.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in ev_) or 1
    return [(e.key, e.self_cpu_time_total / total) for e in ev_[:6]]


def main(sizes: tuple[int, ...] = (1, 128, 1536, 7680), precisions: tuple[str, ...] = ("fp32", "bf16"),
         repeats: int = 5, reencode_max_poses: int = 64, out: str | None = None, seed: int = 0,
         weights: str | None = None) -> dict:
    from rich.console import Console

    from model import GraspEvaluator
    from model.precision import with_precision
    from model.pose import random_rotations

    console = Console(width=200)
    info = machine()
    console.print(f"[bold]equigq bench model[/] {json.dumps(info)}")
    rng = np.random.default_rng(seed)
    pts = _cloud(20_000, rng)
    center = np.zeros((1, 3), np.float32)
    served = GraspEvaluator.load(weights) if weights else GraspEvaluator.load(config="equigqnet")
    cfg = served.config
    if cfg.kind != "gq" or cfg.trans_fusion != "maf":
        raise ValueError(f"weights: {weights!r} is a {cfg.name!r} checkpoint; bench model times EquiGQNet (MAF)")
    info.update(weights_id=served.weights_id, n_points=cfg.n_points, pool_k=cfg.pool_k)
    console.print(f"EquiGQNet {served.weights_id}: {cfg.n_points} points per crop, pool_k {cfg.pool_k}")
    gemm = {p: gemm_peak(p) for p in precisions}
    peaks = {p: g["peak"] for p, g in gemm.items()}
    for p, g in gemm.items():
        console.print(f"GEMM {p} (best of 5), GFLOP/s: " + ", ".join(f"{k} {v:.0f}" for k, v in g.items()))

    rows, result = [], {"machine": info, "gemm_gflops": gemm, "rows": []}
    for prec in precisions:
        ev = with_precision(served, prec)
        lf = GraspEvaluator.load(config="graspgen", random_init=True, seed=seed, precision=prec)
        enc, enc_lf = ev.encode(pts, center), lf.encode(pts, center)
        t_enc = timeit(lambda: ev.encode(pts, center), repeats=3)
        R1, t1 = random_rotations(1, rng), rng.normal(scale=0.02, size=(1, 3))
        flops = {
            "score": _flops(lambda: ev.score(enc, R1, t1)),
            "reencode": _flops(lambda: ev.score_reencode(pts, center, R1, t1)),
            "late": _flops(lambda: lf.score(enc_lf, R1, t1)),
            "encode": _flops(lambda: ev.encode(pts, center)),
        }
        console.print(f"[{prec}] FLOPs/pose: score {flops['score']/1e6:.1f} M, re-encode {flops['reencode']/1e6:.1f} M, "
                      f"late fusion {flops['late']/1e6:.2f} M; encode once {flops['encode']/1e6:.1f} M "
                      f"({t_enc['p50']*1e3:.0f} ms incl. crop + FPS of 20k points)")
        for m in sizes:
            R, t = random_rotations(m, rng), rng.normal(scale=0.02, size=(m, 3))
            ts = timeit(lambda: ev.score(enc, R, t), repeats=repeats if m < 4096 else max(2, repeats // 2))
            tl = timeit(lambda: lf.score(enc_lf, R, t), repeats=repeats)
            mr = min(m, reencode_max_poses)
            tr = timeit(lambda: ev.score_reencode(pts, center, R[:mr], t[:mr]), repeats=2 if mr > 8 else 3,
                        warmup=1 if mr <= 8 else 0, budget_s=120)
            tr_full = tr["p50"] * m / mr
            gflops = flops["score"] * m / ts["p50"] / 1e9
            row = {
                "precision": prec, "M": m,
                "score_ms_p50": round(ts["p50"] * 1e3, 2), "score_ms_p95": round(ts["p95"] * 1e3, 2),
                "reencode_ms": round(tr_full * 1e3, 1) if mr == m else f"{tr_full*1e3:.0f} (x{m}/{mr})",
                "late_ms_p50": round(tl["p50"] * 1e3, 2),
                "speedup_vs_reencode": round(tr_full / ts["p50"], 1),
                "score_vs_late": round(ts["p50"] / tl["p50"], 1),
                "hot_path_gflops": round(gflops, 1),
                "pct_of_gemm_peak": round(100 * gflops / peaks[prec], 1),
            }
            rows.append(row)
            console.print(row)
        if prec == precisions[-1]:
            R, t = random_rotations(256, rng), rng.normal(scale=0.02, size=(256, 3))
            result["where_time_goes"] = _where_time_goes(ev, enc, R, t)
        result.setdefault("flops_per_pose", {})[prec] = flops
    cols = ["precision", "M", "score_ms_p50", "score_ms_p95", "reencode_ms", "late_ms_p50", "speedup_vs_reencode",
            "score_vs_late", "hot_path_gflops", "pct_of_gemm_peak"]
    table = markdown_table(rows, cols)
    console.print(table)
    console.print("where the scoring time goes (self CPU, M=256): " +
                  ", ".join(f"{k} {v:.0%}" for k, v in result.get("where_time_goes", [])))
    result["rows"], result["table"] = rows, table
    if out:
        Path(out).write_text(json.dumps(result, indent=2, default=str))
        console.print(f"wrote {out}")
    return result

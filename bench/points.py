"""Points per crop, cost against benefit (issue 13): the table that decides EquiGQNet's crop size.

``python -m bench.points RUN_A RUN_B ...`` reads training runs of one model that differ only in
``n_points`` (same data, seed and budget, so their lr schedules agree step for step) and prints,
per run: the validation metrics at every grasp budget that all runs reached, the training rate,
and the CEM planning time at N_q = 5 (the paper's budget, the default planner, one thread) of the
candidate checkpoint at the last common budget, all timed in this process one after the other.
Writes ``bench/out/points.json``.
"""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def _metrics(run: Path) -> dict[int, dict]:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return {int(r["seen_grasps"]) // 1000: r for r in rows}  # keyed by thousands of grasps seen


def _train_rate(run: Path) -> float:
    logs = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    return statistics.median(r["grasps_per_s"] for r in logs[1:]) if len(logs) > 1 else float("nan")


def _plan_seconds(ckpt: Path, repeats: int = 3, seed: int = 0) -> tuple[float, float]:
    """(encode s, encode + CEM s) medians at N_q = 5 on the benchmark's synthetic tabletop."""
    import torch

    from bench.plan import bench_scene
    from model import GraspEvaluator
    from planners import plan_cem

    torch.set_num_threads(1)
    ev = GraspEvaluator.from_checkpoint(ckpt)
    pts, _, centers = bench_scene(5, seed)
    enc_s, tot_s = [], []
    for r in range(repeats + 1):
        t0 = time.perf_counter()
        enc = ev.encode(pts, centers)
        t1 = time.perf_counter()
        plan_cem(ev, enc, seed=seed + r)
        if r:  # the first pass warms up allocators and caches
            enc_s.append(t1 - t0)
            tot_s.append(time.perf_counter() - t0)
    return float(np.median(enc_s)), float(np.median(tot_s))


def main(runs: list[str]) -> dict:
    runs_p = [Path(r) for r in runs]
    mets = [_metrics(r) for r in runs_p]
    common = sorted(set.intersection(*(set(m) for m in mets)))
    if not common:
        raise SystemExit("runs: no validation at a common grasp budget yet")
    out = {"runs": [], "common_budgets_k": common}
    for run, m in zip(runs_p, mets):
        r = m[common[-1]]
        ck = run / "candidates" / f"step-{int(r['step']):07d}.pt"
        import torch

        n_points = torch.load(ck, map_location="cpu", weights_only=False)["config"]["n_points"]
        enc_s, plan_s = _plan_seconds(ck)
        out["runs"].append({"run": str(run), "n_points": n_points, "train_grasps_per_s": _train_rate(run),
                            "plan_s_nq5": plan_s, "encode_s_nq5": enc_s,
                            "val": {k: {f: m[k][f] for f in ("val_loss", "auroc", "ap", "acc", "coll_acc")}
                                    for k in common}})
    lines = ["| n_points | budget (k grasps) | val loss | AUROC % | AP % | coll. acc % | train grasps/s | "
             "CEM N_q=5 s (encode s) |", "|---|---|---|---|---|---|---|---|"]
    for r in out["runs"]:
        for k in common:
            v = r["val"][k]
            cost = f"{r['plan_s_nq5']:.2f} ({r['encode_s_nq5']:.2f})" if k == common[-1] else ""
            lines.append(f"| {r['n_points']} | {k} | {v['val_loss']:.4f} | {100 * v['auroc']:.1f} | {100 * v['ap']:.1f} | "
                         f"{100 * v['coll_acc']:.1f} | {r['train_grasps_per_s']:.0f} | {cost} |")
    print("\n".join(lines))
    Path("bench/out").mkdir(parents=True, exist_ok=True)
    Path("bench/out/points.json").write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

"""Aggregate episode logs into the paper's table: GSR and DR with cluster-bootstrap SE, mean
planning time, picks per simulated hour; markdown + JSON.

Definitions (paper, experiment.tex; CONVENTIONS.md):

* GSR = successful attempts / attempts. An attempt is an executed grasp; a ``no_grasp`` answer
  (the planner returned nothing) ends the episode and is counted separately, not as an attempt.
* DR (cluttered) = objects removed by a grasp / objects in the scene at the start. Objects that
  left the workspace are removed from the scene (paper) but do not count as decluttered.
* Planning time = client-side wall time of ``/encode`` + ``/plan`` per attempt (what the robot
  waits for, HTTP included); the server's own handling time (``total_ms`` of both) next to it.
* Picks per simulated hour = successes / (planning time + simulated execution time) x 3600. The
  simulated time covers the approach from pre-grasp, closing, lifting and settling; a floating
  hand has no arm transit, so this is an upper bound on a real cell's rate, not the paper's MPPH.
"""
from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from clients.replay.episode import OUTCOMES, load_log
from clients.replay.stats import N_RESAMPLES, cluster_bootstrap_se, paired_difference, ratio

__all__ = ["summarise", "group_key", "load_logs", "to_markdown", "compare_markdown", "write_report", "paired_rows",
           "paired_markdown", "PAPER"]

#: Paper, simulation results with CEM (GSR %, DR %, planning time s at N_q = 5). Other object sets
#: than ours (IPA-3D1K, Thingi10K, Dex-Net adversarial): context, not a target the same test measures.
PAPER = {
    "equigqnet": {"IPA-3D1K": (100.0, 99.8, 95.2), "Thingi10K": (89.5, 86.0, 92.2), "Dex-Net": 95.3, "plan_s": 0.478},
    "pointnetgpd_published": {"IPA-3D1K": (99.9, 97.9, 92.2), "Thingi10K": (92.9, 91.0, 92.8), "Dex-Net": 94.7, "plan_s": 3.308},
    "graspgen": {"IPA-3D1K": (98.9, 94.1, 91.6), "Thingi10K": (81.4, 71.1, 69.2), "Dex-Net": 81.2, "plan_s": 0.254},
    # ablation (c), Thingi10K cluttered only (method.tex, "Effect of Early Scene-Grasp Fusion")
    "early_fusion_c": {"Thingi10K": (None, 85.6, 89.0)},
}


def load_logs(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    """Logs from files and folders (``*.msgpack`` below them)."""
    logs = []
    for p in paths:
        p = Path(p)
        files = sorted(p.rglob("*.msgpack")) if p.is_dir() else [p]
        logs.extend(load_log(f) for f in files)
    return logs


def group_key(log: dict[str, Any]) -> tuple[str, str, str, str]:
    """(evaluator, planner, setting, object set): one table row."""
    ev = log.get("evaluator") or log["server"]["name"]
    return ev, log["config"]["planner"]["method"], log["kind"], log["spec"]["object_set"]


def summarise(logs: list[dict[str, Any]], n_resamples: int = N_RESAMPLES, seed: int = 0) -> dict[str, Any]:
    """One row of the table from the logs of one group."""
    if not logs:
        raise ValueError("logs: empty")
    by_cluster: dict[str, list] = defaultdict(list)
    for lg in logs:
        by_cluster[lg["cluster"]].append(lg)
    clusters = sorted(by_cluster)
    succ = np.array([sum(lg["successes"] for lg in by_cluster[c]) for c in clusters], float)
    att = np.array([sum(lg["n_attempts"] for lg in by_cluster[c]) for c in clusters], float)
    removed = np.array([sum(lg["removed"] for lg in by_cluster[c]) for c in clusters], float)
    initial = np.array([sum(lg["initial_objects"] for lg in by_cluster[c]) for c in clusters], float)
    attempts = [a for lg in logs for a in lg["attempts"]]
    planned = attempts  # every attempt, no_grasp included, asked the server once
    plan_s = np.array([a["time"]["encode_s"] + a["time"]["plan_s"] for a in planned])
    # The server's own handling time (ms in its timings): planning time minus HTTP and (de)serialisation.
    server_plan_s = np.array([1e-3 * (float(a["encode"]["response"]["timings"].get("total_ms", np.nan))
                                      + float(a["plan"]["response"]["timings"].get("total_ms", np.nan)))
                              for a in planned])
    sim_s = np.array([a["time"]["sim_s"] for a in attempts])
    outcomes = {o: sum(a["outcome"] == o for a in attempts) for o in OUTCOMES}
    cell_s = float(plan_s.sum() + sim_s.sum())
    kind = logs[0]["kind"]
    row = {
        "evaluator": group_key(logs[0])[0], "planner": group_key(logs[0])[1], "setting": kind,
        "object_set": group_key(logs[0])[3],
        "weights_id": logs[0]["server"]["weights_id"], "random_init": bool(logs[0]["server"]["random_init"]),
        "episodes": len(logs), "clusters": len(clusters), "attempts": int(att.sum()), "successes": int(succ.sum()),
        "gsr": ratio(succ, att), "gsr_se": cluster_bootstrap_se(succ, att, n_resamples, seed),
        "outcomes": outcomes,
        "plan_s_mean": float(plan_s.mean()) if len(plan_s) else float("nan"),
        "plan_s_p95": float(np.percentile(plan_s, 95)) if len(plan_s) else float("nan"),
        "server_plan_s_mean": float(np.nanmean(server_plan_s)) if np.isfinite(server_plan_s).any() else float("nan"),
        "crops_mean": float(np.mean([len(a["encode"]["response"]["crops"]) for a in planned])) if planned else 0.0,
        "sim_s_total": float(sim_s.sum()),
        "picks_per_hour": float(succ.sum() / cell_s * 3600.0) if cell_s > 0 else float("nan"),
        "n_resamples": n_resamples,
    }
    if kind == "cluttered":
        row.update(dr=ratio(removed, initial), dr_se=cluster_bootstrap_se(removed, initial, n_resamples, seed),
                   initial_objects=int(initial.sum()), removed=int(removed.sum()),
                   left_workspace=int(sum(lg["left_workspace"] for lg in logs)),
                   ends={e: sum(lg["end"] == e for lg in logs) for e in sorted({lg["end"] for lg in logs})})
    return row


def _pct(v: float | None, se: float | None = None) -> str:
    if v is None or not np.isfinite(v):
        return "–"
    s = f"{100 * v:.1f}"
    if se is not None and np.isfinite(se):
        s += f" ± {100 * se:.1f}"
    return s


def to_markdown(rows: list[dict[str, Any]]) -> str:
    head = ("| evaluator | planner | setting | objects | episodes (clusters) | attempts | GSR % | DR % | "
            "plan s (mean / p95) | picks / sim h | weights |\n|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in sorted(rows, key=lambda r: (r["setting"], r["evaluator"], r["planner"])):
        w = r["weights_id"] + (" (random init)" if r["random_init"] and "random" not in r["weights_id"] else "")
        lines.append(f"| {r['evaluator']} | {r['planner']} | {r['setting']} | {r['object_set']} | "
                     f"{r['episodes']} ({r['clusters']}) | {r['attempts']} | {_pct(r['gsr'], r['gsr_se'])} | "
                     f"{_pct(r.get('dr'), r.get('dr_se'))} | {r['plan_s_mean']:.2f} / {r['plan_s_p95']:.2f} | "
                     f"{r['picks_per_hour']:.0f} | {w} |")
    out = head + "\n".join(lines) + "\n"
    detail = ["", "| evaluator | planner | setting | " + " | ".join(OUTCOMES) + " | ends |",
              "|---|---|---|" + "---|" * len(OUTCOMES) + "---|"]
    for r in sorted(rows, key=lambda r: (r["setting"], r["evaluator"], r["planner"])):
        ends = ", ".join(f"{k} {v}" for k, v in r.get("ends", {}).items()) or "–"
        detail.append(f"| {r['evaluator']} | {r['planner']} | {r['setting']} | "
                      + " | ".join(str(r["outcomes"][o]) for o in OUTCOMES) + f" | {ends} |")
    return out + "\n".join(detail) + "\n"


def write_report(logs: list[dict[str, Any]], out_dir: str | Path, n_resamples: int = N_RESAMPLES) -> list[dict]:
    """``report.md`` and ``report.json`` in ``out_dir``; returns the rows."""
    groups: dict[tuple, list] = defaultdict(list)
    for lg in logs:
        groups[group_key(lg)].append(lg)
    rows = [summarise(g, n_resamples) for _, g in sorted(groups.items())]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.json").write_text(json.dumps({"rows": rows, "paper": PAPER}, indent=1, default=float) + "\n")
    (out_dir / "report.md").write_text(to_markdown(rows))
    return rows


def compare_markdown(labelled: list[tuple[str, list[dict[str, Any]]]]) -> str:
    """One line per labelled run (e.g. one planner change each): isolated and cluttered GSR, DR,
    the outcome breakdown and planning time side by side. ``labelled``: (label, report rows)."""
    keys = ("success", "collision", "empty", "slipped", "no_grasp")
    head = ("| run | evaluator / planner | isolated GSR % | isolated " + " / ".join(keys) + " | cluttered GSR % | "
            "DR % | cluttered " + " / ".join(keys) + " | plan s isolated / cluttered (mean) | weights |\n"
            "|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for label, rows in labelled:
        by = {r["setting"]: r for r in rows}
        iso, clu = by.get("isolated"), by.get("cluttered")
        any_r = iso or clu
        if any_r is None:
            lines.append(f"| {label} | (no logs) | | | | | | | |")
            continue
        bd = lambda r: " / ".join(str(r["outcomes"].get(k, 0)) for k in keys) if r else "–"
        gsr = lambda r: _pct(r["gsr"], r["gsr_se"]) if r else "–"
        t = lambda r: f"{r['plan_s_mean']:.2f}" if r else "–"
        lines.append(f"| {label} | {any_r['evaluator']} / {any_r['planner']} | {gsr(iso)} | {bd(iso)} | {gsr(clu)} | "
                     f"{_pct(clu.get('dr'), clu.get('dr_se')) if clu else '–'} | {bd(clu)} | {t(iso)} / {t(clu)} | "
                     f"{any_r['weights_id']} |")
    return head + "\n".join(lines) + "\n"


def _per_cluster(logs: list[dict[str, Any]], kind: str) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for lg in logs:
        if lg["kind"] == kind:
            out.setdefault(lg["cluster"], np.zeros(4))
            out[lg["cluster"]] += (lg["successes"], lg["n_attempts"], lg["removed"], lg["initial_objects"])
    return out


def paired_rows(ref: list[dict[str, Any]], other: list[dict[str, Any]], n_resamples: int = N_RESAMPLES,
                seed: int = 0) -> list[dict[str, Any]]:
    """``other - ref`` per setting on the clusters both played (GSR; DR too for cluttered), with
    the paired cluster-bootstrap SE (``stats.paired_difference``). ``within_1se``: the difference
    is not below -1 SE (the issue's parity test: ``other`` not worse than ``ref`` by more than one SE)."""
    rows = []
    for kind in ("isolated", "cluttered"):
        a, b = _per_cluster(other, kind), _per_cluster(ref, kind)
        common = sorted(set(a) & set(b))
        if len(common) < 2:
            continue
        A, B = np.array([a[c] for c in common]), np.array([b[c] for c in common])
        row = {"setting": kind, "clusters": len(common), "unmatched": len(set(a) ^ set(b))}
        for name, (n, d) in (("gsr", (0, 1)), ("dr", (2, 3))) if kind == "cluttered" else (("gsr", (0, 1)),):
            diff, se = paired_difference(A[:, n], A[:, d], B[:, n], B[:, d], n_resamples, seed)
            row.update({f"{name}_other": ratio(A[:, n], A[:, d]), f"{name}_ref": ratio(B[:, n], B[:, d]),
                        f"{name}_diff": diff, f"{name}_diff_se": se, f"{name}_within_1se": bool(diff >= -se)})
        rows.append(row)
    return rows


def paired_markdown(labelled: list[tuple[str, list[dict[str, Any]]]]) -> str:
    """One line per (``"A − B"`` label, setting) of ``paired_rows(B_logs, A_logs)``."""
    head = ("| A − B | setting | clusters | GSR % A (B) | GSR A − B ± paired SE (pp) | "
            "DR A − B ± paired SE (pp) | A not below B by > 1 SE |\n|---|---|---|---|---|---|---|\n")
    lines = []
    for label, rows in labelled:
        for r in rows:
            dr = (f"{100 * r['dr_diff']:+.1f} ± {100 * r['dr_diff_se']:.1f}" if "dr_diff" in r else "–")
            ok = r["gsr_within_1se"] and r.get("dr_within_1se", True)
            lines.append(f"| {label} | {r['setting']} | {r['clusters']} | {100 * r['gsr_other']:.1f} "
                         f"({100 * r['gsr_ref']:.1f}) | {100 * r['gsr_diff']:+.1f} ± {100 * r['gsr_diff_se']:.1f} | "
                         f"{dr} | {'yes' if ok else 'no'} |")
    return head + "\n".join(lines)

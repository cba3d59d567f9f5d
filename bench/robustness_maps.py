"""Robustness maps over several val objects: ``equigq eval map`` per (object, yaw), then each
model's Spearman rank correlation of q with the simulated robustness, as mean ± SE over the maps
and paired against the first ``--weights`` (same maps, same ground truth).

    python -m bench.robustness_maps -w model/weights/equigqnet.pt -w model/weights/pointnetgpd_light.pt \
        --objects pybullet:5,household:5 --yaw 0 --yaw 90 --out runs/maps

One map is one object in one isolated pose with one closing-axis direction; its ground truth
(``--gt-grid``² grasps x ``--trials`` physics trials) is the slow part (about a minute) and is
reused from the map's JSON when the run is repeated, so an interrupted run resumes and a new
checkpoint added later costs only its predictions. Writes ``OUT/summary.json`` and
``OUT/summary.png`` (one dot per map and model).
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def parse_objects(spec: str) -> list[str]:
    """``set:n,set:n`` -> the first n usable val ids of each object set (never test objects)."""
    from sim.objects import load_object_set

    ids: list[str] = []
    for part in spec.split(","):
        name, _, n = part.partition(":")
        try:
            k = int(n or 5)
        except ValueError:
            raise ValueError(f"objects: {part!r} is not SET:N") from None
        if k < 1:
            raise ValueError(f"objects: {part!r} needs N >= 1")
        ids += load_object_set(name.strip()).usable_ids("val")[:k]
    return ids


def summarise(maps: list[dict], labels: list[str]) -> dict:
    """Mean ± SE of each label's Spearman over the maps that have it, and the paired difference
    (label − labels[0]) over the maps that have both. NaN correlations (a constant GT or q grid)
    are left out and counted."""
    out: dict = {"n_maps": len(maps), "models": {}}
    ref = labels[0]
    for lab in labels:
        r = np.array([m["rank_correlation"].get(lab, np.nan) for m in maps], np.float64)
        ok = np.isfinite(r)
        row = {"n": int(ok.sum()), "nan": int((~ok).sum())}
        if ok.any():
            row.update(mean=float(r[ok].mean()), se=float(r[ok].std(ddof=1) / math.sqrt(ok.sum())) if ok.sum() > 1
                       else float("nan"))
        if lab != ref:
            d = r - np.array([m["rank_correlation"].get(ref, np.nan) for m in maps], np.float64)
            okd = np.isfinite(d)
            if okd.sum() > 1:
                row.update(paired_minus_ref=float(d[okd].mean()),
                           paired_se=float(d[okd].std(ddof=1) / math.sqrt(okd.sum())), paired_n=int(okd.sum()))
        out["models"][lab] = row
    out["reference"] = ref
    return out


def plot(maps: list[dict], labels: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(labels), 3.4))
    for j, lab in enumerate(labels):
        r = np.array([m["rank_correlation"].get(lab, np.nan) for m in maps])
        x = j + np.linspace(-0.2, 0.2, len(r))
        ax.scatter(x, r, s=14, alpha=0.7)
        ok = np.isfinite(r)
        if ok.any():
            ax.errorbar(j + 0.3, r[ok].mean(), yerr=r[ok].std(ddof=1) / math.sqrt(max(ok.sum(), 1)) if ok.sum() > 1
                        else 0, fmt="ks", capsize=3)
    ax.axhline(0, color="0.6", lw=0.8)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, fontsize=8, rotation=15)
    ax.set_ylabel("Spearman(q, simulated robustness)")
    n_nan = sum(not any(np.isfinite(v) for v in m["rank_correlation"].values()) for m in maps)
    # a map whose simulated grid is all zero (no robust grasp at that height and yaw) has no ranking
    ax.set_title(f"{len(maps)} maps (object x yaw), {n_nan} without a robust grasp (NaN, not drawn); "
                 "square: mean ± SE", fontsize=9)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-w", "--weights", action="append", required=True, help="checkpoint; repeat (first = reference)")
    ap.add_argument("--objects", default="pybullet:5,household:5", help="SET:N,... first N val objects of each set")
    ap.add_argument("--yaw", action="append", type=float, default=None, help="closing-axis yaw, deg; repeat (0, 90)")
    ap.add_argument("--grid", type=int, default=41)
    ap.add_argument("--gt-grid", type=int, default=15)
    ap.add_argument("--trials", type=int, default=25)
    ap.add_argument("--out", type=Path, default=Path("runs/maps"))
    ap.add_argument("--equigq", default=str(Path(sys.executable).with_name("equigq")))
    a = ap.parse_args(argv)
    for w in a.weights:
        if not Path(w).is_file():
            raise SystemExit(f"--weights: {w} is not a file")
    yaws = a.yaw or [0.0, 90.0]
    ids = parse_objects(a.objects)
    a.out.mkdir(parents=True, exist_ok=True)
    jobs = [(oid, y) for oid in ids for y in yaws]
    maps, labels, t0 = [], None, time.time()
    for k, (oid, y) in enumerate(jobs):
        png = a.out / f"{oid.replace('/', '_')}_yaw{y:g}.png"
        cmd = [a.equigq, "eval", "map", *sum((["-w", w] for w in a.weights), []), "--object-id", oid,
               "--yaw-deg", str(y), "--grid", str(a.grid), "--gt-grid", str(a.gt_grid), "--trials", str(a.trials),
               "--out", str(png)]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:  # e.g. an object that rolled off or is not visible: logged, not fatal
            print(f"[{k + 1}/{len(jobs)}] {oid} yaw {y:g}: skipped ({' '.join(p.stderr.replace('│', ' ').split())[-300:]})", flush=True)
            continue
        m = json.loads(png.with_suffix(".json").read_text())
        labels = labels or list(m["rank_correlation"])
        maps.append({"object_id": oid, "yaw_deg": y, "rank_correlation": m["rank_correlation"]})
        el = time.time() - t0
        eta = el / (k + 1) * (len(jobs) - k - 1)
        rho = ", ".join(f"{lab} {r:.2f}" for lab, r in m["rank_correlation"].items())
        print(f"[{k + 1}/{len(jobs)}] {oid} yaw {y:g}: {rho}  ({el / (k + 1):.0f} s/map, ETA {eta / 60:.1f} min)",
              flush=True)
    if not maps:
        raise SystemExit("no map could be made")
    summary = {**summarise(maps, labels), "weights": a.weights, "objects": a.objects, "yaws": yaws,
               "grid": a.grid, "gt_grid": a.gt_grid, "trials": a.trials, "maps": maps}
    (a.out / "summary.json").write_text(json.dumps(summary, indent=1))
    plot(maps, labels, a.out / "summary.png")
    for lab, r in summary["models"].items():
        pair = (f"; minus {summary['reference']}: {r['paired_minus_ref']:+.3f} ± {r['paired_se']:.3f}"
                if "paired_minus_ref" in r else "")
        print(f"{lab}: Spearman {r.get('mean', float('nan')):.3f} ± {r.get('se', float('nan')):.3f} "
              f"over {r['n']} maps{pair}")
    return summary


if __name__ == "__main__":
    main()

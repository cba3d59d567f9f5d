"""The cost/accuracy front (issue 17): each model's CEM planning time at N_q = 5 from one
``equigq bench plan`` run against its cell GSR from replay reports, one panel per cell setting.

    python -m bench.front --bench bench/out/plan_v2_pool_fp32_t2.json \
        --cell equigqnet=runs/unseen/hhtest-viewpoint --cell equigqnet@k64=runs/local/test-household-k64 \
        --cell pointnetgpd_light=runs/unseen/hhtest-light-viewpoint --out bench/out/front_household_test.png

Each ``--cell LABEL=DIR`` names a benched model (a label of the bench run) and the replay folder
whose ``report.json`` holds its GSR, or that report itself (the copies kept in
clients/replay/results, so a clean clone redraws the picture); error bars are the reports'
cluster-bootstrap SEs. A point is on the front when no other model of its panel is at least as fast
and at least as successful, and strictly better in one of the two (means; the SEs are drawn, not
used, so "on the front" is the optimistic reading for a model within noise of a dominating one). The plot
is the picture of a measurement, not a new one: both inputs keep their own commands.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def front_points(bench: dict, cells: dict[str, Path], n_q: int = 5) -> list[dict]:
    """One point per (label, setting): the label's bench p50 at ``n_q`` and the report's GSR."""
    p50 = {r["config"]: r["total_p50"] for r in bench["rows"] if r["part"] == "a" and r["x"] == n_q}
    pts = []
    for label, folder in cells.items():
        if label not in p50:
            raise ValueError(f"cell: {label!r} is not a model of the bench run (have {sorted(p50)})")
        report = Path(folder) if Path(folder).is_file() else Path(folder) / "report.json"
        if not report.is_file():
            raise ValueError(f"cell: no report.json in {str(folder)!r} (equigq replay run writes it)")
        for row in json.loads(report.read_text())["rows"]:
            pts.append({"label": label, "setting": row["setting"], "objects": row["object_set"],
                        "plan_s": p50[label], "gsr": row["gsr"], "gsr_se": row["gsr_se"],
                        "weights_id": row["weights_id"]})
    for p in pts:
        p["on_front"] = not any(dominates(q, p) for q in pts if q["setting"] == p["setting"])
    return pts


def dominates(q: dict, p: dict) -> bool:
    """q is at least as fast and as successful as p, and strictly better in one of the two."""
    return (q["plan_s"] <= p["plan_s"] and q["gsr"] >= p["gsr"]
            and (q["plan_s"] < p["plan_s"] or q["gsr"] > p["gsr"]))


def plot(pts: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = sorted({p["setting"] for p in pts})
    fig, axes = plt.subplots(1, len(settings), figsize=(4.6 * len(settings), 3.6), squeeze=False)
    labels = list(dict.fromkeys(p["label"] for p in pts))
    colors = dict(zip(labels, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, s in zip(axes[0], settings):
        panel = [p for p in pts if p["setting"] == s]
        for p in panel:
            # hollow marker: dominated (another model is at least as fast and as successful)
            ax.errorbar(p["plan_s"], 100 * p["gsr"], yerr=100 * p["gsr_se"], fmt="o", capsize=3,
                        color=colors[p["label"]], mfc=colors[p["label"]] if p["on_front"] else "none",
                        label=f"{p['label']} ({p['weights_id']})")
        front = sorted((p for p in panel if p["on_front"]), key=lambda p: p["plan_s"])
        ax.step([p["plan_s"] for p in front], [100 * p["gsr"] for p in front], where="post",
                color="0.5", lw=0.8, zorder=0)
        ax.set_xscale("log")
        ax.set_xlabel("CEM planning time at N_q = 5 (s, bench)")
        ax.set_ylabel("GSR % (cell, ± SE)")
        ax.set_title(f"{s}, {pts[0]['objects']} objects")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", type=Path, required=True, help="JSON of one equigq bench plan run")
    ap.add_argument("--cell", action="append", required=True, help="LABEL=REPLAY_DIR (repeatable)")
    ap.add_argument("--n-q", type=int, default=5)
    ap.add_argument("--out", type=Path, required=True, help="PNG; the points go next to it as JSON")
    a = ap.parse_args(argv)
    cells = {}
    for c in a.cell:
        label, sep, folder = c.partition("=")
        if not sep or not label or not folder:
            ap.error(f"--cell: expected LABEL=REPLAY_DIR, got {c!r}")
        cells[label] = Path(folder)
    bench = json.loads(a.bench.read_text())
    try:
        pts = front_points(bench, cells, a.n_q)
    except ValueError as e:
        ap.error(str(e))
    m = bench["machine"]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    plot(pts, a.out, f"bench: {m['cpu']}, {m['threads']} threads, {bench['precision']} ({a.bench.name}); "
                     f"cell GSR from replay reports")
    a.out.with_suffix(".json").write_text(json.dumps({"bench": str(a.bench), "n_q": a.n_q, "points": pts}, indent=1))
    return pts


if __name__ == "__main__":
    main()

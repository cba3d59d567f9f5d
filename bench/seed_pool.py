"""Pool replay results over suite seeds: the mean of the suites' figures, with the standard error
of that mean from the suites' own (independent) standard errors, sqrt(sum SE_i^2) / n. Suites of
different seeds play different objects, poses and scenes, so they are independent samples of the
same protocol; their episodes are not pooled into one bootstrap because episode ids repeat across
seeds.

    python -m bench.seed_pool report  runs/u/pb/equigqnet/report.json runs/u1/pb/equigqnet/report.json
    python -m bench.seed_pool paired  results/u-pb-s0-paired.json results/u-pb-s1-paired.json
    python -m bench.seed_pool gap     TEST_S0.json TEST_S1.json -- HOUSEHOLD_S0.json HOUSEHOLD_S1.json

``report``: per (evaluator, setting), GSR and DR (% ± SE). ``paired``: per (reference, setting), the
paired GSR and DR differences of ``equigq replay paired --json`` (pp ± SE) and whether the first
model is below the reference by more than one SE. ``gap``: per (evaluator, setting) in both pools,
the second pool's GSR and DR minus the first's (issue 13's household − test objects), SE
sqrt(SE_a^2 + SE_b^2): the two pools play different objects, so nothing pairs them.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path


def _mean_se(vals: list[tuple[float, float]]) -> tuple[float, float]:
    n = len(vals)
    return sum(v for v, _ in vals) / n, math.sqrt(sum(s * s for _, s in vals)) / n


def pool_reports(files: list[str]) -> list[dict]:
    """One row per (evaluator, object set, setting) present in every file."""
    groups: dict[tuple, list[dict]] = {}
    for f in files:
        for r in json.loads(Path(f).read_text())["rows"]:
            groups.setdefault((r["evaluator"], r["object_set"], r["setting"]), []).append(r)
    out = []
    for (ev, objs, setting), rows in sorted(groups.items()):
        if len(rows) != len(files):
            continue
        g = _mean_se([(r["gsr"], r["gsr_se"]) for r in rows])
        row = {"evaluator": ev, "object_set": objs, "setting": setting, "suites": len(rows),
               "gsr": g[0], "gsr_se": g[1], "attempts": sum(r["attempts"] for r in rows)}
        if all("dr" in r for r in rows):
            row["dr"], row["dr_se"] = _mean_se([(r["dr"], r["dr_se"]) for r in rows])
        out.append(row)
    return out


def pool_paired(files: list[str]) -> list[dict]:
    """One row per (reference, setting) present in every file."""
    groups: dict[tuple, list[dict]] = {}
    for f in files:
        for ref, rows in json.loads(Path(f).read_text()).items():
            for r in rows:
                groups.setdefault((ref, r["setting"]), []).append(r)
    out = []
    for (ref, setting), rows in sorted(groups.items()):
        if len(rows) != len(files):
            continue
        d = _mean_se([(r["gsr_diff"], r["gsr_diff_se"]) for r in rows])
        row = {"reference": ref, "setting": setting, "suites": len(rows), "gsr_diff": d[0], "gsr_diff_se": d[1],
               "gsr_within_1se": d[0] >= -d[1]}
        if all("dr_diff" in r for r in rows):
            e = _mean_se([(r["dr_diff"], r["dr_diff_se"]) for r in rows])
            row.update(dr_diff=e[0], dr_diff_se=e[1], dr_within_1se=e[0] >= -e[1])
        out.append(row)
    return out


def pool_gap(files_a: list[str], files_b: list[str]) -> list[dict]:
    """One row per (evaluator, setting) pooled in both: pool b minus pool a, unpaired."""
    if not files_a or not files_b:
        raise ValueError("files_a, files_b: expected at least one report in each pool")
    pa = {(r["evaluator"], r["setting"]): r for r in pool_reports(files_a)}
    out = []
    for r in pool_reports(files_b):
        a = pa.get((r["evaluator"], r["setting"]))
        if a is None:
            continue
        row = {"evaluator": r["evaluator"], "setting": r["setting"], "objects": f"{r['object_set']} - {a['object_set']}",
               "suites": (a["suites"], r["suites"]), "gsr_diff": r["gsr"] - a["gsr"],
               "gsr_diff_se": math.hypot(r["gsr_se"], a["gsr_se"])}
        if "dr" in r and "dr" in a:
            row.update(dr_diff=r["dr"] - a["dr"], dr_diff_se=math.hypot(r["dr_se"], a["dr_se"]))
        out.append(row)
    return out


def _pct(v: float, se: float, sign: bool = False) -> str:
    return f"{100 * v:{'+' if sign else ''}.1f} ± {100 * se:.1f}"


def main(argv: list[str]) -> str:
    if len(argv) < 2 or argv[0] not in ("report", "paired", "gap") or {"-h", "--help"} & set(argv):
        raise SystemExit(__doc__)
    missing = [f for f in argv[1:] if f != "--" and not Path(f).is_file()]
    if missing:  # a usage message naming them, not a traceback from deep in the pooling
        raise SystemExit(f"{argv[0]}: not a file: {', '.join(missing)}")
    if argv[0] == "gap":
        if "--" not in argv:
            raise SystemExit("gap: expected FIRST_POOL... -- SECOND_POOL...")
        k = argv.index("--")
        lines = ["| evaluator | setting | objects | suites | GSR diff pp | DR diff pp |", "|---|---|---|---|---|---|"]
        for r in pool_gap(argv[1:k], argv[k + 1:]):
            dr = _pct(r["dr_diff"], r["dr_diff_se"], True) if "dr_diff" in r else "–"
            lines.append(f"| {r['evaluator']} | {r['setting']} | {r['objects']} | {r['suites'][0]} + {r['suites'][1]} "
                         f"| {_pct(r['gsr_diff'], r['gsr_diff_se'], True)} | {dr} |")
        return "\n".join(lines)
    lines = []
    if argv[0] == "report":
        lines += ["| evaluator | objects | setting | suites | attempts | GSR % | DR % |", "|---|---|---|---|---|---|---|"]
        for r in pool_reports(argv[1:]):
            dr = _pct(r["dr"], r["dr_se"]) if "dr" in r else "–"
            lines.append(f"| {r['evaluator']} | {r['object_set']} | {r['setting']} | {r['suites']} | {r['attempts']} "
                         f"| {_pct(r['gsr'], r['gsr_se'])} | {dr} |")
    else:
        lines += ["| reference | setting | suites | GSR diff pp | DR diff pp | not below by > 1 SE (GSR / DR) |",
                  "|---|---|---|---|---|---|"]
        for r in pool_paired(argv[1:]):
            dr = _pct(r["dr_diff"], r["dr_diff_se"], True) if "dr_diff" in r else "–"
            ok = ("yes" if r["gsr_within_1se"] else "no") + (
                f" / {'yes' if r['dr_within_1se'] else 'no'}" if "dr_diff" in r else "")
            lines.append(f"| {r['reference']} | {r['setting']} | {r['suites']} | "
                         f"{_pct(r['gsr_diff'], r['gsr_diff_se'], True)} | {dr} | {ok} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main(sys.argv[1:]))

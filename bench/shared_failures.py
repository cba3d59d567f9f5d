"""Failures every model shares on the test objects, and how low objects fare (RESULTS.md W).

Every model has the same ``no_grasp`` count on the test-object isolated suites and 2-8 ``empty``
closes per suite, which points at the objects rather than at a model. Four checks, by the
object's *observed top*: the highest point of its label in the camera's cloud (what a planner
sees; a flat object lying on the table has a low one):

* ``cell``: replay logs, attempts and outcomes by observed top (the scenes are rebuilt and
  re-rendered from the log, checked against its digests, so ``--no-clouds`` logs work); in clutter
  the object is the one the grasp closes on.
* ``labels``: for the attempts with the given outcomes, the same grasp in the same scene
  through the labeller (``clients.replay.label.label_attempts``: ``sim.trial.label_grasp``, 25
  perturbed trials, the full protocol, the object between the pads) and one nominal teleported
  trial: does the training signal agree with the cell?
* ``picks``: every executed pick of one or more models' suites through the labeller: the mean
  robustness of what each model picked, with its cluster-bootstrap SE (the cell's clusters), and each
  model against the first, paired on the same episodes. One Bernoulli outcome per pick is what
  the cell's GSR counts; the picks' 25-trial robustness estimates the same success rate (under the
  label's perturbations) with the outcome's own coin flip averaged out.
* ``calibration``: a validation folder scored as ``equigq eval`` scores it, its collision-free
  grasps by observed top: mean label, mean predicted q, AUROC of q on them, and the label of
  the grasp a ranking planner would pick per object.

    L=clients/replay/results/logs      # the committed logs of RESULTS W (equigq replay pack)
    python -m bench.shared_failures cell $L/pb-s0-isolated/equigqnet $L/pb-s1-isolated/equigqnet
    python -m bench.shared_failures labels $L/pb-s0-isolated/equigqnet --outcomes empty,slipped
    python -m bench.shared_failures picks equigqnet=$L/pb-s0-isolated/equigqnet light=$L/pb-s0-isolated/light
    python -m bench.shared_failures calibration data/v2/val --weights model/weights/equigqnet.pt
"""
from __future__ import annotations

import argparse
import json
import logging
from collections import Counter, defaultdict

import numpy as np

from clients.replay.label import grasped_label  # the object a grasp closes on

#: m, edges of the observed-top bins: flat objects, low objects, the rest.
TOP_BINS = (0.0, 0.025, 0.04, np.inf)


def bin_name(lo: float, hi: float) -> str:
    return f"< {hi * 1e3:.0f} mm" if lo == 0 else (f">= {lo * 1e3:.0f} mm" if hi == np.inf else
                                                   f"{lo * 1e3:.0f}-{hi * 1e3:.0f} mm")


def top_bin(top: float, bins=TOP_BINS) -> str:
    """The name of the bin of ``bins`` (increasing edges, m) that holds ``top`` (m)."""
    if not np.isfinite(top):
        raise ValueError(f"top: expected a finite height in m, got {top!r}")
    for lo, hi in zip(bins[:-1], bins[1:]):
        if lo <= top < hi:
            return bin_name(lo, hi)
    raise ValueError(f"top: {top!r} m is outside the bins {bins!r}")


def observed_tops(points: np.ndarray, labels: np.ndarray) -> dict[int, float]:
    """label -> highest z (m) of that object's points in the cloud (the table, label < 0, is left out)."""
    points, labels = np.asarray(points), np.asarray(labels)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) != len(labels):
        raise ValueError(f"points, labels: expected (N, 3) and (N,), got {points.shape} and {labels.shape}")
    return {int(k): float(points[labels == k, 2].max()) for k in np.unique(labels) if k >= 0}


def cell_rows(logs) -> list[dict]:
    """One row per isolated attempt (executed or declined) and per executed cluttered attempt:
    episode, object, its observed top, outcome. A cluttered attempt's object is the one its grasp
    closes on (``grasped_label``); the scene is rebuilt as the attempt saw it (``attempt_cells``)."""
    from clients.replay.episode import attempt_cells

    rows = []
    for log in logs:
        if log["kind"] not in ("isolated", "cluttered"):
            continue
        isolated = log["kind"] == "isolated"
        for k, att, _cell, points, labels in attempt_cells(log, declined=isolated):
            lab = 0 if isolated else grasped_label(points, labels, att["grasp"])
            tops = observed_tops(points, labels)
            rows.append({"episode": log["episode"], "attempt": k, "outcome": att["outcome"],
                         "object": None if lab is None else log["spec"]["objects"][lab]["object_id"],
                         "top_m": tops.get(lab, float("nan")) if lab is not None else float("nan")})
    return rows


def pick_summary(rows_by_model: dict[str, list[dict]]) -> list[dict]:
    """Mean label robustness of each model's picks (clusters: each row's ``cluster``, the cell's),
    and each model minus the first on the episodes both executed (paired cluster bootstrap,
    ``clients.replay.stats``)."""
    from clients.replay.stats import cluster_bootstrap_se, paired_difference, ratio

    def per_cluster(rows, episodes):
        objs = sorted({r["cluster"] for r in rows if r["episode"] in episodes})
        num = np.array([sum(r["label_robustness"] for r in rows
                            if r["cluster"] == o and r["episode"] in episodes) for o in objs])
        den = np.array([sum(1 for r in rows if r["cluster"] == o and r["episode"] in episodes) for o in objs], float)
        return objs, num, den

    names = list(rows_by_model)
    if not names:
        raise ValueError("rows_by_model: empty")
    out = []
    ref = rows_by_model[names[0]]
    for name in names:
        rows = rows_by_model[name]
        eps = {r["episode"] for r in rows}
        _, num, den = per_cluster(rows, eps)
        row = {"model": name, "picks": int(den.sum()), "robustness": ratio(num, den),
               "robustness_se": cluster_bootstrap_se(num, den),
               "cell_gsr": float(np.mean([r["cell"] == "success" for r in rows])),
               "label_collisions": int(sum(r["label_collision"] for r in rows))}
        if name != names[0]:
            both = eps & {r["episode"] for r in ref}
            oa, na, da = per_cluster(rows, both)
            ob, nb, db = per_cluster(ref, both)
            if oa != ob:
                raise ValueError(f"{name} and {names[0]}: the shared episodes cover different clusters")
            row["minus_first"], row["minus_first_se"] = paired_difference(na, da, nb, db)
        out.append(row)
    return out


def object_family(src, o) -> str:
    """``"random_urdfs"`` or ``"household"``: the object set of ``o``, one of a
    ``sim.trainset.GraspTrainSet``'s ``objects``."""
    from sim.scene import SceneSpec

    oid = SceneSpec.from_json(src.specs[o.scene]).objects[o.instance].object_id
    return "random_urdfs" if oid.startswith("random_urdfs") else "household"


def calibration_rows(weights, data, bins=TOP_BINS) -> list[dict]:
    """Validation grasps of ``data`` by object family and observed top, scored as ``equigq eval``
    scores them: on the collision-free ones, how many, their mean label, the mean q of ``weights``
    and its AUROC; ``top1_label``: the mean over objects of the label (0 when it collides) of the
    candidate a ranking planner would pick, the highest q (1 - c) of the object's grasps that pass
    the planner's table test."""
    from model.evaluator import GraspEvaluator
    from model.metrics import binarize, roc_auc
    from sim.trainset import GraspTrainSet, score_objects, table_admissible_mask

    ev = GraspEvaluator.from_checkpoint(weights)
    src = GraspTrainSet(data, ev.n_points, ev.crop_radius, augment=False, grasps_per_crop=1 << 30)
    groups: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for oi, _enc, res in score_objects(ev, src):
        o = src.objects[oi]
        pts, lab = src.clouds[o.scene]
        top = float(pts[lab == o.instance, 2].max())
        family = object_family(src, o)
        rows = o.grasps
        q, c = np.asarray(res.quality, np.float64), np.asarray(res.collision, np.float64)
        y = np.where(src.c[rows] < 0.5, src.q[rows], 0.0).astype(np.float64)
        free = src.c[rows] < 0.5
        # what a ranking planner executes: the best score q (1 - c) of the candidates its table test keeps
        adm = table_admissible_mask(src.R[rows], src.t[rows])
        pick = float(y[adm][np.argmax((q * (1 - c))[adm])]) if adm.any() else float("nan")
        groups[(family, top_bin(top, bins))].append((q[free], y[free], pick))
    out = []
    for (family, b), parts in sorted(groups.items()):
        q = np.concatenate([p[0] for p in parts])
        y = np.concatenate([p[1] for p in parts])
        yb = binarize(y)
        out.append({"weights_id": ev.weights_id, "family": family, "top": b, "objects": len(parts),
                    "grasps": int(len(q)), "label_mean": float(y.mean()), "q_mean": float(q.mean()),
                    "auroc": float(roc_auc(yb, q)) if 0 < yb.sum() < len(yb) else float("nan"),
                    "top1_label": float(np.nanmean([p[2] for p in parts]))})
    return out


def _by_bin(rows: list[dict]) -> dict[str, Counter]:
    out: dict[str, Counter] = defaultdict(Counter)
    for r in rows:
        out[top_bin(r["top_m"]) if np.isfinite(r["top_m"]) else "not seen"][r["outcome"]] += 1
    return out


def main(argv=None) -> None:
    from clients.replay.label import label_picks
    from clients.replay.report import load_logs

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # the labeller's progress
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("check", choices=["cell", "labels", "picks", "calibration"])
    ap.add_argument("paths", nargs="+", help="cell, labels: replay log folders; picks: NAME=FOLDER per model "
                                             "(the first is the reference); calibration: one dataset folder")
    ap.add_argument("--outcomes", default="empty,slipped", help="labels: the cell outcomes to relabel (all: every one)")
    ap.add_argument("--weights", action="append", default=[], help="calibration: checkpoint(s)")
    ap.add_argument("--json", default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    if a.check == "cell":
        rows = cell_rows(load_logs(a.paths))
        for b, c in sorted(_by_bin(rows).items()):
            n = sum(v for k, v in c.items() if k != "no_grasp")
            print(f"observed top {b}: {sum(c.values())} trials or attempts, {n} executed, GSR {c['success'] / max(n, 1):.3f}, {dict(c)}")
        for obj in sorted({r["object"] for r in rows if r["outcome"] != "success"}):
            mine = [r for r in rows if r["object"] == obj]
            print(f"  {obj}: top {1e3 * np.nanmedian([r['top_m'] for r in mine]):.0f} mm, "
                  f"{dict(Counter(r['outcome'] for r in mine))}")
    elif a.check == "labels":
        rows = label_picks(load_logs(a.paths), set(a.outcomes.split(",")))
        for r in rows:
            what = "collision" if r["label_collision"] else f"{r['label_successes']}/{r['label_trials']}"
            print(f"{r['episode']} #{r['attempt']}: cell {r['cell']}, teleported {r['teleported']}, label {what}, q {r['q']:.2f}")
    elif a.check == "picks":
        spec = [p.split("=", 1) for p in a.paths]
        if any(len(s) != 2 or not s[0] for s in spec):
            ap.error("picks: paths must be NAME=FOLDER")
        by = {n: label_picks(load_logs([f]), {"all"}) for n, f in spec}
        if a.json:  # the labelled picks are the costly part: keep them even if the summary fails
            with open(a.json, "w") as f:
                json.dump({"check": a.check, "paths": a.paths, "rows": {"picks": by}}, f, indent=1)
        rows = pick_summary(by)
        for r in rows:
            extra = (f", minus {spec[0][0]} {100 * r['minus_first']:+.1f} ± {100 * r['minus_first_se']:.1f} pp"
                     if "minus_first" in r else "")
            print(f"{r['model']}: {r['picks']} picks, label robustness {100 * r['robustness']:.1f} ± "
                  f"{100 * r['robustness_se']:.1f} % (cell GSR {100 * r['cell_gsr']:.1f} %; "
                  f"{r['label_collisions']} labelled collisions){extra}")
        rows = {"summary": rows, "picks": by}
    else:
        if len(a.paths) != 1 or not a.weights:
            ap.error("calibration: one dataset folder and at least one --weights")
        rows = [r for w in a.weights for r in calibration_rows(w, a.paths[0])]
        for r in rows:
            print(f"{r['weights_id']} {r['family']:12s} top {r['top']:>9s}: {r['grasps']:6d} collision-free grasps "
                  f"of {r['objects']:3d} objects, label {r['label_mean']:.3f}, q {r['q_mean']:.3f}, AUROC {r['auroc']:.3f}, "
                  f"top-1 label {r['top1_label']:.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"check": a.check, "paths": a.paths, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()

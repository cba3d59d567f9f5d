"""Where a model's collision-free ranking falls behind another's (issue 13, RESULTS X).

On a dataset folder (validation, or a seeded subset of training objects), every grasp is scored by
each checkpoint as ``equigq eval`` scores it, and two counts a model could lack are taken from the
first checkpoint's crop: the fraction of crop points inside the light PointNetGPD's closing-region
box (the feature it appends to its pooled vector) and inside the hand's closing region
(CONVENTIONS.md "Hand geometry"). On the collision-free grasps (label: robustness >= 0.5) it reports
each score's AUROC by object family, and the AUROC of a logistic model of the first checkpoint's
logit plus each extra input, fitted on half the objects and scored on the other half (2-fold): an
extra input the first model lacks would raise it.

``--probe-train`` also fits a linear probe (L2 logistic regression) on each checkpoint's pooled
feature, the input of its MLP head, on a training subset's collision-free grasps, and scores it on
the examined folder's: if a probe on a model's own pooled feature ranks no better than the model,
what its head lacks is in the feature, not in the head.

    python -m bench.ranking_gap data/v2/val --weights A.pt --weights B.pt
    python -m bench.ranking_gap data/v2/train --max-grasps 25000 --seed 3 --weights A.pt --weights B.pt
    python -m bench.ranking_gap data/v2/val --weights A.pt --weights B.pt --probe-train data/v2/train
"""
from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.optimize import minimize

#: (half x, half y, z from, z to) in the grasp frame, metres
BOXES = {"light_box": (0.055, 0.025, -0.07, 0.01),  # ModelConfig.gpd_region
         "closing_region": (0.04, 0.0105, -0.05, 0.0)}  # CONVENTIONS.md: |x| <= 0.04, |y| <= 0.0105, z in [-0.05, 0]


def inside_box(points: np.ndarray, R: np.ndarray, t_rel: np.ndarray, box) -> np.ndarray:
    """(M, N) bool: which centred crop points (N, 3), or each grasp's own (M, N, 3), lie inside
    ``box`` = (h_x, h_y, z_0, z_1) in the frame of each grasp (R (M, 3, 3), t_rel (M, 3) from the
    crop centre)."""
    hx, hy, z0, z1 = box
    p = np.einsum("mnj,mjk->mnk", points - t_rel[:, None], R)  # R^T (p - t) per grasp
    return (np.abs(p[..., 0]) <= hx) & (np.abs(p[..., 1]) <= hy) & (p[..., 2] >= z0) & (p[..., 2] <= z1)


def inside_fraction(crop: np.ndarray, R: np.ndarray, t_rel: np.ndarray, box) -> np.ndarray:
    """Fraction of the (N, 3) centred crop points inside ``box`` of each grasp (R (M, 3, 3), t_rel
    (M, 3) from the crop centre), counted as the light model counts them (resampled repeats too)."""
    return inside_box(crop[None], R, t_rel, box).mean(1)


def score_rows(data, weights: list[str], max_grasps: int | None = None, seed: int = 0,
               features: bool = False) -> dict[str, np.ndarray]:
    """Per grasp: object index, family, collision, robustness, each checkpoint's q, each box fraction;
    ``features``: also each checkpoint's pooled feature (``h<i>``, the input of its head)."""
    from model.evaluator import GraspEvaluator
    from bench.shared_failures import object_family
    from sim.trainset import GraspTrainSet, score_objects

    if not weights:
        raise ValueError("weights: expected at least one checkpoint")
    evs = [GraspEvaluator.from_checkpoint(w) for w in weights]
    ev0 = evs[0]
    src = GraspTrainSet(data, ev0.n_points, ev0.crop_radius, augment=False, grasps_per_crop=1 << 30,
                        max_grasps=max_grasps, seed=seed)
    cols: dict[str, list] = {k: [] for k in ("object", "family", "collision", "robustness",
                                              *(f"q{i}" for i in range(len(evs))), *BOXES)}
    for i, ev in enumerate(evs):
        seen: list[np.ndarray] = []
        hook = ev.net.head.register_forward_hook(
            lambda _m, inp, _o: seen.append(inp[0].detach().float().numpy().copy())) if features else None
        try:
            for oi, enc, res in score_objects(ev, src):
                cols[f"q{i}"].append(np.asarray(res.quality, np.float64))
                if features:
                    cols.setdefault(f"h{i}", []).append(np.concatenate(seen))
                    seen.clear()
                if i:
                    continue
                o = src.objects[oi]
                g = o.grasps
                t_rel = src.t[g] - enc.centers[0]  # the boxes in the first checkpoint's crop
                for name, box in BOXES.items():
                    cols[name].append(inside_fraction(enc.points[0], src.R[g], t_rel, box))
                cols["object"].append(np.full(len(g), oi))
                cols["family"].append(np.full(len(g), object_family(src, o)))
                cols["collision"].append(src.c[g].astype(np.float64))
                cols["robustness"].append(src.q[g].astype(np.float64))
        finally:
            if hook is not None:
                hook.remove()
    out = {k: np.concatenate(v) for k, v in cols.items()}
    out["weights_id"] = np.array([ev.weights_id for ev in evs])
    return out


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-4, 1 - 1e-4)
    return np.log(p / (1 - p))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-4) -> np.ndarray:
    """Weights (D + 1,) of a logistic regression (last: the intercept), inputs standardised by the caller."""
    A = np.hstack([X, np.ones((len(X), 1))])

    def loss(w):
        z = A @ w
        nll = np.logaddexp(0.0, z) - y * z
        grad = A.T @ (1.0 / (1.0 + np.exp(-z)) - y)
        return nll.mean() + l2 * w[:-1] @ w[:-1], grad / len(y) + 2 * l2 * np.r_[w[:-1], 0.0]

    return minimize(loss, np.zeros(A.shape[1]), jac=True, method="L-BFGS-B").x


def two_fold_auroc(X: np.ndarray, y: np.ndarray, objects: np.ndarray) -> float:
    """AUROC of a logistic model of X, each half of the objects scored by the fit on the other half."""
    from model.metrics import roc_auc

    fold = objects % 2
    z = np.zeros(len(y))
    for f in (0, 1):
        tr, te = fold != f, fold == f
        mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-12
        w = fit_logistic((X[tr] - mu) / sd, y[tr])
        z[te] = ((X[te] - mu) / sd) @ w[:-1] + w[-1]
    return float(roc_auc(y, z))


def probe_auroc(train: dict[str, np.ndarray], test: dict[str, np.ndarray], i: int, l2: float = 3e-3) -> dict:
    """A linear probe of checkpoint ``i``'s pooled feature ``h<i>``: fitted on ``train``'s
    collision-free grasps (label robustness >= 0.5), standardised by them; its AUROC on both."""
    from model.metrics import roc_auc

    ft, fv = train["collision"] < 0.5, test["collision"] < 0.5
    Xt, Xv = train[f"h{i}"][ft], test[f"h{i}"][fv]
    yt, yv = (train["robustness"][ft] >= 0.5).astype(np.float64), (test["robustness"][fv] >= 0.5).astype(np.float64)
    mu, sd = Xt.mean(0), Xt.std(0) + 1e-6
    w = fit_logistic((Xt - mu) / sd, yt, l2=l2)
    z = lambda X: ((X - mu) / sd) @ w[:-1] + w[-1]  # noqa: E731
    return {"model": i, "features": int(Xt.shape[1]), "l2": l2, "train_grasps": int(ft.sum()),
            "probe_train_auroc": float(roc_auc(yt, z(Xt))), "probe_auroc": float(roc_auc(yv, z(Xv))),
            "model_auroc": float(roc_auc(yv, test[f"q{i}"][fv]))}


def within_object_auroc(y: np.ndarray, s: np.ndarray, objects: np.ndarray) -> float:
    """Pairs ranked right within one object: P(s_pos > s_neg) over every (positive, negative) pair of
    the same object, ties counted half -- each object's AUROC weighted by its pairs. A planner ranks
    one object's grasps against each other, so this is the ranking it uses; the pooled AUROC also
    credits ranking one object above another."""
    from model.metrics import roc_auc

    right, pairs = 0.0, 0
    for o in np.unique(objects):
        m = objects == o
        n_pos = int((y[m] > 0.5).sum())
        n = n_pos * (int(m.sum()) - n_pos)
        if n:
            right += roc_auc(y[m], s[m]) * n
            pairs += n
    return float(right / pairs) if pairs else float("nan")


def summarise(rows: dict[str, np.ndarray]) -> list[dict]:
    """Per family (and all): collision-free grasps, positive rate, each score's AUROC, and the 2-fold
    AUROC of the first checkpoint's logit plus each box fraction and plus the second checkpoint's."""
    from model.metrics import roc_auc

    n_models = sum(1 for k in rows if k.startswith("q") and k[1:].isdigit())
    out = []
    for fam in ("all", "random_urdfs", "household"):
        m = (rows["collision"] < 0.5) & ((rows["family"] == fam) if fam != "all" else True)
        y = (rows["robustness"][m] >= 0.5).astype(np.float64)
        if not (0 < y.sum() < len(y)):
            continue
        r = {"family": fam, "grasps": int(m.sum()), "positive_rate": float(y.mean())}
        for i in range(n_models):
            r[f"auroc_q{i}"] = float(roc_auc(y, rows[f"q{i}"][m]))
        for i in range(n_models):
            r[f"auroc_within_q{i}"] = within_object_auroc(y, rows[f"q{i}"][m], rows["object"][m])
        for name in BOXES:
            r[f"auroc_{name}"] = float(roc_auc(y, rows[name][m]))
        base = _logit(rows["q0"][m])[:, None]
        r["auroc_q0_refit"] = two_fold_auroc(base, y, rows["object"][m])
        for name in BOXES:
            r[f"auroc_q0+{name}"] = two_fold_auroc(np.hstack([base, rows[name][m][:, None]]), y, rows["object"][m])
        if n_models > 1:
            r["auroc_q0+q1"] = two_fold_auroc(np.hstack([base, _logit(rows["q1"][m])[:, None]]), y, rows["object"][m])
        out.append(r)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="dataset folder (e.g. data/v2/val)")
    ap.add_argument("--weights", action="append", default=[], help="checkpoint (repeat; the first is the one examined)")
    ap.add_argument("--max-grasps", type=int, default=None, help="a seeded subset of objects with this many grasps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--probe-train", default=None, help="training folder for a linear probe of each pooled feature")
    ap.add_argument("--probe-max-grasps", type=int, default=25000)
    ap.add_argument("--probe-seed", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    if not a.weights:
        ap.error("--weights: give at least one checkpoint")
    probe = a.probe_train is not None
    rows = score_rows(a.data, a.weights, a.max_grasps, a.seed, features=probe)
    summary = summarise(rows)
    probes = []
    if probe:
        train = score_rows(a.probe_train, a.weights, a.probe_max_grasps, a.probe_seed, features=True)
        probes = [probe_auroc(train, rows, i) for i in range(len(a.weights))]
    ids = rows["weights_id"].tolist()
    print("q0..: " + ", ".join(f"q{i} = {w} ({p})" for i, (w, p) in enumerate(zip(ids, a.weights))))
    for r in summary:
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}))
    for r in probes:
        print("probe " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"data": a.data, "weights": a.weights, "weights_id": ids, "max_grasps": a.max_grasps,
                       "seed": a.seed, "summary": summary, "probes": probes,
                       **({"probe_train": a.probe_train, "probe_max_grasps": a.probe_max_grasps,
                           "probe_seed": a.probe_seed} if probe else {})}, f, indent=1)


if __name__ == "__main__":
    main()

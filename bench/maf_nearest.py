"""Issue 17 lever, measured alone: EquiGQNet's max-pool over only the K crop points nearest each
grasp's position instead of all N (the projection is 97 % of its per-grasp FLOPs, so K = N/4
would cut its scoring cost ~4x). The mean-pool half of MAF (eq. maf_aggregation) still runs over
every point: it costs one projection per grasp, not one per point.

The shipped weights are scored as they are (no retraining with the restriction), on a validation
folder through ``cli.evaluate.evaluate_checkpoint``, so K = N reproduces ``equigq eval`` exactly.

    python -m bench.maf_nearest --data data/v2/val --k 128 --k 256 --k 384 --k 512 \
        --out bench/out/maf_nearest_v2val.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from model.evaluator import _SHARED_CHUNK_FLOATS, GraspEvaluator
from model.fusion import align_features


def nearest_max_logits(ev: GraspEvaluator, enc, R: np.ndarray, t: np.ndarray, idx: np.ndarray, k: int) -> np.ndarray:
    """Logits (M, 2) of EquiGQNet with ``max_n`` taken over the k crop points nearest ``t_j - c_i``."""
    net, dt = ev._scoring_net()
    cfg = net.cfg
    if cfg.pool_k:
        raise ValueError(f"weights: {ev.weights_id} already pools over pool_k={cfg.pool_k} points; this lever "
                         "restricts an all-point MAF (pool_k 0)")
    per = max(1, _SHARED_CHUNK_FLOATS // net.floats_per_grasp)
    Rt, tt = ev._tensor(R).to(dt), ev._tensor(t - enc.centers[idx]).to(dt)
    it = torch.from_numpy(idx)
    pts = ev._tensor(enc.points)
    feats_all = enc.features[0].to(dt)
    out = []
    with torch.inference_mode():
        for s in range(0, len(R), per):
            sl = slice(s, s + per)
            Rs, ts = Rt[sl], tt[sl]
            feats = align_features(feats_all.index_select(0, it[sl]), Rs)
            mid, late = net._pose_inputs(Rs, ts / cfg.crop_radius)
            x = net.maf.mix(feats.flatten(2), mid if net.d_action else None)  # (M, N, D)
            if net.maf.point_mlp is not None:  # ModelConfig.point_hidden, as MidLevelActionFusion applies it
                x = x + net.maf.point_mlp(x)
            n = x.shape[1]
            if k < n:
                d = ((pts.index_select(0, it[sl]) - ts.float().unsqueeze(1)) ** 2).sum(-1)
                sel = torch.topk(d, k, dim=1, largest=False).indices
                xs = torch.gather(x, 1, sel.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
            else:
                xs = x
            W, b = net.maf.proj.weight, net.maf.proj.bias
            h_max = torch.matmul(xs, W.to(x.dtype).t()).amax(1) + b
            h_mean = net.maf.proj(torch.bmm(x.new_full((len(x), 1, n), 1.0 / n), x).squeeze(1))
            h = torch.cat([h_max, h_mean], -1)
            if net.d_late:
                h = torch.cat([h, late], -1)
            out.append(net.head(h).float())
    return torch.cat(out).cpu().numpy()


def main(argv: list[str] | None = None) -> list[dict]:
    from cli.evaluate import evaluate_checkpoint

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    # the weights this lever was measured on (3d53c10d4ba8, all-point MAF), pinned: the shipped file
    # may pool over fewer points itself (ModelConfig.pool_k)
    ap.add_argument("--weights", default="model/weights/v2_progress/equigqnet_long/candidates/step-0002497.pt")
    ap.add_argument("--data", required=True)
    ap.add_argument("--k", type=int, action="append", required=True)
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    rows, real = [], GraspEvaluator._run
    for k in a.k:
        if k < 1:
            ap.error("--k: expected a positive number of points")
        GraspEvaluator._run = lambda self, enc, R, t, idx, reencode, k=k: nearest_max_logits(self, enc, R, t, idx, k)
        try:
            t0 = time.perf_counter()
            m = evaluate_checkpoint(Path(a.weights), Path(a.data), precision=a.precision)
        finally:
            GraspEvaluator._run = real
        row = {"k": k, **{f: m[f] for f in ("n", "acc", "ap", "auroc", "auroc_free", "adm_auroc", "weights_id")},
               "precision": a.precision, "seconds": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        print(json.dumps(row))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"data": a.data, "weights": a.weights, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()

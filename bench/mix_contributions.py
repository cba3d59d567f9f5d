"""How much each input block of MAF's MixConv adds to its pre-activation (clients/replay/RESULTS.md
AA): the aligned features (``W_x``), the grasp position ``a_ij`` (``W_a``) and, with
``ModelConfig.point_local``, the grasp-frame point coordinates (``W_p``). A block a trained network
does not use adds little next to the others, whatever its weights' initial scale was.

    python -m bench.mix_contributions data/v2/val --weights model/weights/v2_progress/equigqnet_k64p/final.pt
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

__all__ = ["mix_contributions"]


@torch.no_grad()
def mix_contributions(mix, x: torch.Tensor, action: torch.Tensor | None) -> dict[str, float]:
    """mix: a ``model.layers.MixConv``; x (M, N, sum d_l + d_point) and action (M, d_a), its inputs.
    The standard deviation of each block's term of ``W x + W_a a`` (BN folded in eval mode, so every
    block is scaled alike): keys "features", "action" (with ``d_action``), "points" (with ``d_point``)."""
    W, Wa, _ = mix._weights()
    d = x.shape[-1] - mix.d_point
    if d != sum(mix.dims):
        raise ValueError(f"x: expected {sum(mix.dims) + mix.d_point} numbers per point, got {x.shape[-1]}")
    out = {"features": float((x[..., :d] @ W[:, :d].t()).std())}
    if mix.d_point:
        out["points"] = float((x[..., d:] @ W[:, d:].t()).std())
    if Wa is not None and action is not None:
        out["action"] = float((action @ Wa.t()).std())
    return out


def main(argv=None) -> None:
    from model.evaluator import GraspEvaluator
    from sim.trainset import GraspTrainSet, score_objects

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="a data v2 folder, e.g. data/v2/val")
    ap.add_argument("--weights", required=True, help="an EquiGQNet checkpoint (kind gq, pool_k > 0)")
    ap.add_argument("--max-grasps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ev = GraspEvaluator.from_checkpoint(args.weights)
    maf = getattr(ev.net, "maf", None)
    if maf is None:
        raise SystemExit(f"--weights: {args.weights} has no MAF (not an EquiGQNet checkpoint)")
    seen: list[dict[str, float]] = []
    hook = maf.mix.register_forward_hook(
        lambda m, inp, _o: seen.append(mix_contributions(m, inp[0], inp[1] if len(inp) > 1 else None)))
    try:
        src = GraspTrainSet(args.data, ev.n_points, ev.crop_radius, augment=False, grasps_per_crop=1 << 30,
                            max_grasps=args.max_grasps, seed=args.seed)
        for _ in score_objects(ev, src):
            pass
    finally:
        hook.remove()
    print(json.dumps({"weights_id": ev.weights_id, "chunks": len(seen),
                      **{k: round(float(np.mean([s[k] for s in seen])), 4) for k in seen[0]}}))


if __name__ == "__main__":
    main()

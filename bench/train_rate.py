"""Training throughput (grasp samples per second of ``Trainer.train_step``) of one model config,
optionally A/B against the dense ``amax`` max pool that ``model.fusion.max_projection`` replaced.

    python -m bench.train_rate --config equigqnet --data runs/v2/data/train [--ab-dense-pool]

Both variants run in one process on the same batches, alternated, so that load on the other core
affects them alike (MODEL_CARD.md, "Restart on a fresh clone").
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time


def dense_max_projection(x, W):
    """The replaced form: the whole (M, N, P) projection, then ``amax`` (autograd's tie-splitting backward)."""
    import torch

    return torch.matmul(x, W.to(x.dtype).t()).amax(dim=1)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="equigqnet")
    ap.add_argument("--data", required=True, help="training dataset folder")
    ap.add_argument("--n-points", type=int, default=None, help="points per crop (default: the config's)")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per variant and round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--precision", default="auto", choices=("auto", "bf16", "fp32"))
    ap.add_argument("--ab-dense-pool", action="store_true", help="also time the dense amax pool, alternated")
    a = ap.parse_args(argv)
    import torch

    from model import fusion
    from model.config import get_config
    from model.train import TrainConfig, Trainer
    from sim.trainset import GraspTrainSet

    torch.set_num_threads(a.threads)
    cfg = get_config(a.config, **({"n_points": a.n_points} if a.n_points else {}))
    src = GraspTrainSet(a.data, cfg.n_points, cfg.crop_radius, grasps_per_crop=32, crops_per_batch=8, augment=True,
                        seed=0, progress=False)
    with tempfile.TemporaryDirectory() as out:
        tr = Trainer(cfg, TrainConfig(epochs=1, precision=a.precision, seed=0, threads=a.threads), src, out,
                     progress=False)
        batches = [src.batch(0, i) for i in range(a.steps + 1)]
        tr.train_step(batches[0])  # warm-up
        variants = {"max_projection": fusion.max_projection}
        if a.ab_dense_pool:
            variants["dense_amax"] = dense_max_projection
        acc = {k: [0.0, 0] for k in variants}
        try:
            for _ in range(a.rounds):
                for name, f in variants.items():
                    fusion.max_projection = f
                    for b in batches[1:]:
                        t = time.perf_counter()
                        tr.train_step(b)
                        acc[name][0] += time.perf_counter() - t
                        acc[name][1] += len(b)
        finally:
            fusion.max_projection = variants["max_projection"]
    res = {"config": cfg.name, "n_points": cfg.n_points, "threads": a.threads, "precision": tr.tc.precision,
           "grasps_per_s": {k: round(g / t, 1) for k, (t, g) in acc.items()}}
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()

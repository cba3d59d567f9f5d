"""`equigq train`."""
from __future__ import annotations

import json
from pathlib import Path

import typer


def train(
    config: str = typer.Option("equigqnet", help="model config or alias (model/config.py)"),
    data: list[Path] = typer.Option(..., help="training dataset folder (equigq data generate / onpolicy); repeat "
                                    "to train on several folders concatenated (e.g. --data data/v2/train --data "
                                    "data/v2/onpolicy), each verified"),
    repeat: list[int] | None = typer.Option(None, help="times each --data folder's grasps appear per epoch, one "
                                            "per --data in order (default 1 each): e.g. --data data/v2/train "
                                            "--repeat 1 --data <onpolicy> --repeat 5 oversamples the picks"),
    out: Path = typer.Option(..., help="run folder: last.pt (resumable), final.pt, log.jsonl, metrics.jsonl"),
    val: Path | None = typer.Option(None, help="validation dataset folder, evaluated at every epoch end"),
    epochs: float = typer.Option(5.0, help="passes over the data (paper 5); fractions allowed"),
    budget_grasps: int | None = typer.Option(None, help="grasp samples to train on (overrides --epochs: "
                                             "epochs = budget / training grasps)"),
    lr_decay_every: float | None = typer.Option(None, help="epochs between x0.95 lr steps; default: epochs / 25, "
                                                "the paper's 25 steps (0.2 epoch of 5) spread over the run"),
    val_every_grasps: int | None = typer.Option(None, help="validate (and keep a candidate checkpoint) every N "
                                                "grasp samples; default: at every epoch end"),
    patience: int | None = typer.Option(None, help="stop after this many validations without val-loss gain "
                                        "(the plateau); default: run the whole budget"),
    lr: float | None = typer.Option(None, help="initial lr (default: the config's, paper 1e-3; GraspGen 1e-4)"),
    n_points: int | None = typer.Option(None, help="points per crop (paper 1024); lower only for a budget, say why"),
    pool_k: int | None = typer.Option(None, min=0, help="MAF pools each grasp over the K crop points nearest its "
                                      "closing region (ModelConfig.pool_k; 0: all points, the paper)"),
    pool_metric: str | None = typer.Option(None, help="which K points --pool-k keeps: sphere (nearest the "
                                           "closing-region centre) or hand (nearest in the grasp frame scaled to "
                                           "the light model's box: the open fingers included; ModelConfig.pool_metric)"),
    equiv_widths: str | None = typer.Option(None, help="retained vector channels per encoder level, comma-separated "
                                            "(ModelConfig.equiv_widths; paper 1,1,1,1); with --init from a "
                                            "narrower checkpoint, model.widen keeps its function at the start"),
    point_hidden: int | None = typer.Option(None, min=0, help="hidden units of a residual point-wise layer after "
                                            "MixConv (ModelConfig.point_hidden; 0: none, the paper); with --init "
                                            "from a checkpoint without it, it starts as a no-op"),
    point_local: bool | None = typer.Option(None, "--point-local/--no-point-local", help="MAF also reads each "
                                            "pooled point's grasp-frame coordinates (ModelConfig.point_local; needs "
                                            "--pool-k); with --init from a checkpoint without them, they start unused"),
    support_band: float | None = typer.Option(None, min=0.0, max=0.05, help="leave points within this many metres "
                                              "of the table out of the crops (ModelConfig.support_band; 0: paper)"),
    grasps_per_crop: int = typer.Option(32, help="grasps sharing one crop encoding"),
    crops_per_batch: int = typer.Option(8, help="crops (grasp groups) per optimiser step"),
    max_grasps: int | None = typer.Option(None, help="train on a seeded subset of objects with this many grasps"),
    table_admissible: bool = typer.Option(False, help="train on the grasps that pass the planner's table test only "
                                          "(the poses the default planner asks about)"),
    precision: str = typer.Option("auto", help="bf16 (autocast), fp32, or auto: bf16 where the CPU has it in "
                                  "hardware (or on CUDA), else fp32; a resumed run may change it (recorded)"),
    seed: int = typer.Option(0),
    threads: int | None = typer.Option(None, help="torch intra-op threads"),
    device: str | None = typer.Option(None, help="cpu / cuda (default: cuda when available)"),
    resume: bool = typer.Option(True, help="continue from OUT/last.pt when it exists"),
    init: Path | None = typer.Option(None, help="start from this checkpoint's weights (fine-tuning: fresh optimizer "
                                     "and schedule; same model config); ignored when resuming OUT/last.pt"),
    progress: bool = typer.Option(True),
) -> None:
    """Train a model with the paper's recipe on a generated dataset."""
    import torch

    from model.config import get_config
    from model.train import TrainConfig, Trainer, resolve_precision
    from sim.trainset import GraspTrainSet

    overrides = {**({"n_points": n_points} if n_points else {}), **({"pool_k": pool_k} if pool_k is not None else {}),
                 **({"support_band": support_band} if support_band is not None else {}),
                 **({"point_hidden": point_hidden} if point_hidden is not None else {}),
                 **({"pool_metric": pool_metric} if pool_metric is not None else {}),
                 **({"point_local": point_local} if point_local is not None else {})}
    if equiv_widths is not None:
        try:
            overrides["equiv_widths"] = tuple(int(w) for w in equiv_widths.split(","))
        except ValueError as e:
            raise typer.BadParameter(f"expected comma-separated integers, got {equiv_widths!r}",
                                     param_hint="--equiv-widths") from e
        if min(overrides["equiv_widths"]) < 1:
            raise typer.BadParameter(f"every level needs >= 1 channel, got {equiv_widths!r}", param_hint="--equiv-widths")
    try:
        cfg = get_config(config, **overrides)
    except ValueError as e:  # e.g. pool_k above n_points, or on a model that does not pool per grasp
        # a level count that does not match the config's other widths is --equiv-widths' error too
        widths = equiv_widths is not None and "widths" in str(e)
        hint = ("--point-local" if "point_local" in str(e) else "--pool-metric" if "pool_metric" in str(e) else "--pool-k" if "pool_k" in str(e) else "--point-hidden" if "point_hidden" in str(e)
                else "--equiv-widths" if widths else "--config")
        raise typer.BadParameter(str(e), param_hint=hint) from e
    try:
        precision, precision_why = resolve_precision(precision, device)
    except (ValueError, RuntimeError) as e:
        raise typer.BadParameter(str(e), param_hint="--precision") from e
    try:
        # one folder is passed as itself, not as a list of one: the run is the same as before
        src = GraspTrainSet(data[0] if len(data) == 1 else data, cfg.n_points, cfg.crop_radius,
                            grasps_per_crop=grasps_per_crop, crops_per_batch=crops_per_batch, augment=True, seed=seed,
                            max_grasps=max_grasps, progress=progress, support_band=cfg.support_band,
                            table_admissible=table_admissible, repeat=repeat or None)
    except ValueError as e:  # ShardCorrupt, a missing manifest, mixed splits, a folder given twice
        raise typer.BadParameter(str(e), param_hint="--repeat" if str(e).startswith("repeat") else "--data") from e
    if budget_grasps is not None:
        if budget_grasps < 1:
            raise typer.BadParameter(f"expected >= 1, got {budget_grasps}", param_hint="--budget-grasps")
        epochs = budget_grasps / src.epoch_grasps
    try:
        tc = TrainConfig(epochs=epochs, lr=lr, precision=precision, seed=seed, threads=threads,
                         lr_decay_every=lr_decay_every if lr_decay_every is not None else epochs / 25,
                         val_every_grasps=val_every_grasps, patience=patience)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    vsrc = None
    if val is not None:
        vsrc = GraspTrainSet(val, cfg.n_points, cfg.crop_radius, grasps_per_crop=128, crops_per_batch=4,
                             augment=False, seed=seed, progress=progress, support_band=cfg.support_band)
    typer.echo(f"model {cfg.name} ({cfg.description}); train {src.n_grasps} grasps / {len(src.objects)} objects"
               + (f" from {len(data)} folders" if len(data) > 1 else "")
               + (f" ({src.epoch_grasps} an epoch with --repeat {src.repeat})" if src.epoch_grasps != src.n_grasps
                  else "")
               + (f", val {vsrc.n_grasps} grasps" if vsrc else "") + f"; out {out}")
    trainer = Trainer(cfg, tc, src, out, val_src=vsrc, device=device, progress=progress)
    if init is not None and not (resume and (out / "last.pt").exists()):
        try:
            trainer.init_weights(init)
        except ValueError as e:
            raise typer.BadParameter(str(e), param_hint="--init") from e
        typer.echo(f"weights from {init} ({trainer.init_from['weights_id']})")
    n_par = sum(p.numel() for p in trainer.net.parameters())
    typer.echo(f"{n_par:,} parameters, {trainer.steps_per_epoch} steps/epoch, {trainer.total_steps} steps "
               f"({epochs:.2f} epochs), lr {trainer.base_lr:g} x{tc.lr_decay} every {tc.lr_decay_every:.3g} epochs, "
               f"{precision} ({precision_why}), threads {torch.get_num_threads()}")
    meta = trainer.fit(resume=resume)
    last = meta["history"][-1] if meta["history"] else {}
    typer.echo(json.dumps({"final": str(out / "final.pt"), "train_seconds": meta["train_seconds"],
                           "seen_grasps": meta["seen_grasps"], "stop_reason": meta["stop_reason"], "val": last},
                          indent=1))


def average(
    checkpoints: list[Path] = typer.Argument(..., help="finished checkpoints of one model (final.pt or candidates), "
                                                      "e.g. the ends of restarted-lr cycles"),
    data: Path = typer.Option(..., help="training dataset folder: the BatchNorm statistics are re-estimated on it"),
    out: Path = typer.Option(..., help="the averaged checkpoint (the evaluator's format)"),
    bn_batches: int = typer.Option(200, min=1, help="training batches for the BatchNorm statistics"),
    seed: int = typer.Option(0, help="seed of the training batches"),
    threads: int | None = typer.Option(None, help="torch intra-op threads"),
    progress: bool = typer.Option(True),
) -> None:
    """Stochastic weight averaging (model/averaging.py): the mean of the checkpoints' weights, then
    BatchNorm statistics recomputed on training batches."""
    import hashlib
    import time

    import torch

    from model.averaging import average_checkpoints, recompute_batchnorm
    from sim.trainset import GraspTrainSet

    if threads:
        torch.set_num_threads(threads)
    try:
        cfg, net, sources = average_checkpoints(checkpoints)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="CHECKPOINTS") from e
    try:
        src = GraspTrainSet(data, cfg.n_points, cfg.crop_radius, augment=True, seed=seed, progress=progress,
                            support_band=cfg.support_band)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--data") from e
    t0 = time.perf_counter()
    n = recompute_batchnorm(net, cfg, src, bn_batches)
    meta = {"swa": {"sources": sources, "bn_batches": n, "bn_seed": seed, "bn_data": src.describe(),
                    "bn_seconds": round(time.perf_counter() - t0, 1)}}
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": cfg.to_dict(), "state_dict": net.state_dict(), "meta": meta}, out)
    wid = hashlib.sha256(out.read_bytes()).hexdigest()[:12]
    typer.echo(f"{out}: {cfg.name}, mean of {len(sources)} checkpoints "
               f"({', '.join(s['weights_id'] for s in sources)}), BatchNorm from {n} batches "
               f"in {meta['swa']['bn_seconds']} s; weights {wid}")

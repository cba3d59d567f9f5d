"""`equigq bench` sub-commands. Each prints machine, torch version, threads and dtype; record the
figures in bench/RESULTS.md with the date."""
from __future__ import annotations

from typing import Optional

import typer

from bench.plan import DEFAULT_CONFIGS, DEFAULT_SLOW

app = typer.Typer(no_args_is_help=True)


def _ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(",") if x.strip())


@app.command("model")
def model(
    sizes: str = typer.Option("1,128,1536,7680", help="comma-separated pose counts M"),
    precision: str = typer.Option("fp32,bf16", help="comma-separated: fp32, bf16"),
    repeats: int = typer.Option(5, min=1),
    reencode_max_poses: int = typer.Option(64, min=1, help="re-encode at most this many poses, then scale per pose"),
    out: Optional[str] = typer.Option(None, help="write the full result as JSON"),
    threads: Optional[int] = typer.Option(None, min=1, help="torch intra-op threads (default: torch's)"),
    weights: Optional[str] = typer.Option(None, help="EquiGQNet checkpoint to time (default: the shipped "
                                                     "model/weights/equigqnet.pt; its config sets the cost)"),
) -> None:
    """score (encode once, rotate features) vs score_reencode vs late fusion; FLOPs and GFLOP/s."""
    if threads:
        import torch

        torch.set_num_threads(threads)
    from bench.model import main

    precs = tuple(p.strip() for p in precision.split(","))
    bad = [p for p in precs if p not in ("fp32", "bf16")]
    if bad:
        raise typer.BadParameter(f"unknown precision {bad}", param_hint="--precision")
    try:
        main(sizes=_ints(sizes), precisions=precs, repeats=repeats, reencode_max_poses=reencode_max_poses, out=out,
             weights=weights)
    except ValueError as e:  # a missing checkpoint (path_or_name) or one that is not EquiGQNet (weights)
        raise typer.BadParameter(str(e), param_hint="--weights") from None


def _pairs(items: list[str], hint: str, what: str) -> dict[str, str]:
    """``NAME=VALUE`` options (repeatable) -> dict; a malformed or repeated one names the option."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise typer.BadParameter(f"expected {what}, got {item!r}", param_hint=hint)
        if name.strip() in out:
            raise typer.BadParameter(f"{name.strip()!r} given twice", param_hint=hint)
        out[name.strip()] = value.strip()
    return out


@app.command("plan")
def plan(
    configs: str = typer.Option(",".join(DEFAULT_CONFIGS),
                                help="comma-separated models; CONFIG@VARIANT benches another checkpoint of CONFIG "
                                     "(give it with --weights CONFIG@VARIANT=PATH)"),
    reference: str = typer.Option("equigqnet", help="the model every ratio is taken against (a name from --configs)"),
    n_q: str = typer.Option("1,2,5,10", help="numbers of crops N_q"),
    n_g: str = typer.Option("64,128,256,512,1024,2048", help="grasps per crop N_g"),
    precision: str = typer.Option("fp32", help="fp32 or bf16, the same for every model"),
    threads: Optional[int] = typer.Option(None, min=1, help="torch intra-op threads (default: torch's)"),
    repeats: int = typer.Option(1, min=1, help="timed runs per point (p50/p95 over them)"),
    weights: list[str] = typer.Option([], help="NAME=PATH: bench this checkpoint for model NAME (repeatable); "
                                               "others: shipped weights, else a seeded random init"),
    cell: list[str] = typer.Option([], help="LABEL=REPLAY_DIR: per-attempt planning time of the replay "
                                            "episode logs below REPLAY_DIR, next to the bench (repeatable)"),
    iterations: int = typer.Option(10, min=0, help="CEM iterations (paper 10)"),
    samples: int = typer.Option(128, min=1, help="CEM samples per iteration (paper 128)"),
    seeds_per_crop: int = typer.Option(256, min=1, help="CEM seeds per crop (paper 256)"),
    slow: str = typer.Option(",".join(DEFAULT_SLOW),
                             help="comma-separated models timed on a reduced budget and extrapolated per evaluation"),
    slow_budget: str = typer.Option("16,1,16,32", help="reduced budget: seeds,iterations,samples,max N_g"),
    out: str = typer.Option("bench/out/plan_latency", help="output prefix for .md/.json/.png"),
) -> None:
    """Planning latency vs N_q and N_g of every evaluator the service serves (EquiGQNet, early
    fusion (c), PointNetGPD published and light, late fusion), with EquiGQNet's speed-up over each."""
    from bench.plan import main

    if precision not in ("fp32", "bf16"):
        raise typer.BadParameter(f"expected fp32 or bf16, got {precision!r}", param_hint="--precision")
    budget = _ints(slow_budget)
    if len(budget) != 4 or min(budget) < 0 or budget[0] < 1 or budget[2] < 1 or budget[3] < 1:
        raise typer.BadParameter(f"expected seeds,iterations,samples,max_ng (iterations may be 0), got {slow_budget!r}",
                                 param_hint="--slow-budget")
    kw = dict(configs=tuple(c.strip() for c in configs.split(",") if c.strip()), n_q=_ints(n_q), n_g=_ints(n_g),
              precision=precision, threads=threads, repeats=repeats, iterations=iterations, samples=samples,
              seeds_per_crop=seeds_per_crop, slow=tuple(c.strip() for c in slow.split(",") if c.strip()),
              slow_seeds=budget[0], slow_iterations=budget[1], slow_samples=budget[2], slow_ng=budget[3],
              weights=_pairs(weights, "--weights", "NAME=PATH"), cells=_pairs(cell, "--cell", "LABEL=REPLAY_DIR"),
              reference=reference, out=out)
    try:
        main(**kw)
    except ValueError as e:
        # main's errors start with the argument's name ("weights: ..."): report it as the option
        hint = _PLAN_ARGS.get(str(e).split(":", 1)[0])
        if hint is None:  # not about an argument: a real failure, keep its traceback
            raise
        raise typer.BadParameter(str(e), param_hint=hint) from None


_PLAN_ARGS = {"precision": "--precision", "configs": "--configs", "config": "--configs", "weights": "--weights",
              "cells": "--cell", "reference": "--reference", "n_q": "--n-q", "n_g": "--n-g", "repeats": "--repeats", "threads": "--threads"}


@app.command("admissibility")
def admissibility(
    n_q: int = typer.Option(5, min=1, help="crops (objects) per observation"),
    repeats: int = typer.Option(3, min=1),
    weights: Optional[str] = typer.Option(None, help="checkpoint; default the shipped weights of --config"),
    config: str = typer.Option("equigqnet"),
    threads: Optional[int] = typer.Option(None, min=1, help="torch intra-op threads"),
    out: Optional[str] = typer.Option(None, help="write the result as JSON"),
) -> None:
    """Cost of the planner's scene tests: per 1,000 poses, and CEM at N_q with them on vs the paper's planner."""
    from bench.admissibility import main

    main(n_q=n_q, repeats=repeats, weights=weights, config=config, threads=threads, out=out)


@app.command("service")
def service(
    poses: int = typer.Option(1536, min=1),
    points: int = typer.Option(20_000, min=1),
    repeats: int = typer.Option(10, min=1),
    replicas: Optional[str] = typer.Option(
        None, help="comma-separated replica counts, e.g. 1,2: the scale benchmark instead (robots against N "
                   "replicas sharing one Redis; bench/scale.py)"),
    robots: int = typer.Option(8, min=1, help="--replicas: closed-loop robot threads"),
    duration: float = typer.Option(60.0, min=1, help="--replicas: measured seconds per replica count"),
    scores: int = typer.Option(3, min=1, help="--replicas: /score calls per pick"),
    batching: bool = typer.Option(True, "--batching/--no-batching",
                                  help="--replicas: also /score-only load with micro-batching on and off"),
    weights: Optional[str] = typer.Option(None, help="checkpoint (default: the shipped weights)"),
    plan_crops: int = typer.Option(5, min=0, help="N_q of the /plan-through-the-SDK vs in-process comparison "
                                   "(paper CEM budget; 0: skip it)"),
    plan_repeats: Optional[int] = typer.Option(None, min=1, help="timed /plan rounds (default: --repeats)"),
    out: Optional[str] = typer.Option(None, help="write the full result as JSON"),
) -> None:
    """/score over HTTP (JSON and binary) vs in-process; /encode of large clouds; /plan through the
    SDK vs planners.plan_cloud in process at N_q = --plan-crops. With --replicas:
    throughput and p95 per endpoint against 1..N replicas, micro-batching on/off, Redis cost per /score."""
    if replicas:
        from bench.scale import main as scale

        counts = _ints(replicas)
        if not counts or min(counts) < 1:
            raise typer.BadParameter("replica counts must be positive integers, e.g. 1,2", param_hint="--replicas")
        scale(replicas=counts, robots=robots, duration_s=duration, scores=scores, weights=weights,
              poses=64 if poses == 1536 else poses, batching=batching, out=out)
        return
    from bench.service import main

    main(poses=poses, points=points, repeats=repeats, weights=weights, out=out, plan_crops=plan_crops,
         plan_repeats=plan_repeats)

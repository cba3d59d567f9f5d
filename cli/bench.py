"""`equigq bench` sub-commands. Each prints machine, torch version, threads and dtype; record the
figures in bench/RESULTS.md with the date."""
from __future__ import annotations

from typing import Optional

import typer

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
    main(sizes=_ints(sizes), precisions=precs, repeats=repeats, reencode_max_poses=reencode_max_poses, out=out)


@app.command("plan")
def plan(
    n_q: str = typer.Option("1,2,5,10", help="numbers of crops N_q"),
    n_g: str = typer.Option("64,128,256,512,1024,2048", help="grasps per crop N_g"),
    out: str = typer.Option("bench/out/plan_latency", help="output prefix for .md/.json/.png"),
) -> None:
    """Planning latency vs N_q and N_g: EquiGQNet vs early fusion (c) vs late fusion."""
    from bench.plan import main

    main(n_q=_ints(n_q), n_g=_ints(n_g), out=out)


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
    out: Optional[str] = typer.Option(None, help="write the full result as JSON"),
) -> None:
    """/score over HTTP (JSON and binary) vs in-process; /encode of large clouds. With --replicas:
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

    main(poses=poses, points=points, repeats=repeats, weights=weights, out=out)

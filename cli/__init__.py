"""The ``equigq`` console script. One sub-command module per concern; each imports its heavy
dependencies inside the command so that ``equigq --help`` stays fast."""
from __future__ import annotations

import typer

from cli import bench, data, evaluate, replay, serve, train

app = typer.Typer(no_args_is_help=True, add_completion=False, help="EquiGQNet grasp-scoring service and tools.")
app.command("serve")(serve.serve)
app.add_typer(data.app, name="data", help="Generate and inspect the synthetic grasp dataset (sim/).")
app.command("train")(train.train)
app.command("average")(train.average)
app.add_typer(evaluate.app, name="eval", help="Validation metrics and robustness maps.")
app.add_typer(bench.app, name="bench", help="Benchmarks (results go to bench/RESULTS.md).")
app.add_typer(replay.app, name="replay", help="Simulated robot-cell episodes against a service (clients/replay/).")

__all__ = ["app"]

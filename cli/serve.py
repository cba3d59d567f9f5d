"""`equigq serve`: run the FastAPI service under uvicorn."""
from __future__ import annotations

import typer


def serve(host: str = typer.Option("127.0.0.1"), port: int = typer.Option(8000)) -> None:
    """Start the grasp-scoring service."""
    raise typer.Exit("not implemented yet (issue 5)")

"""`equigq train`."""
from __future__ import annotations

import typer


def train(config: str = typer.Option("equigqnet")) -> None:
    """Train a model on a generated dataset."""
    raise typer.Exit("not implemented yet (issue 6)")

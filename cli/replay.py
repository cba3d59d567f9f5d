"""`equigq replay`."""
from __future__ import annotations

import typer


def replay() -> None:
    """Run simulated robot-cell episodes against a service."""
    raise typer.Exit("not implemented yet (issue 7)")

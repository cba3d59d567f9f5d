"""`equigq serve`: run the FastAPI service under uvicorn."""
from __future__ import annotations

import typer


def serve(
    host: str = typer.Option("127.0.0.1", help="interface to bind (0.0.0.0 for every interface)"),
    port: int = typer.Option(8000, min=0, max=65535, help="TCP port"),
    access_log: bool = typer.Option(True, help="one log line per request"),
) -> None:
    """Start the grasp-scoring service. Configuration comes from EQUIGQ_* environment variables
    (see service/README.md); they are validated and printed (secrets masked) before start-up."""
    import logging

    from pydantic import ValidationError

    from service.main import create_app
    from service.server import run
    from service.settings import get_settings

    try:
        settings = get_settings()
    except ValidationError as e:
        for err in e.errors():
            name = "EQUIGQ_" + "_".join(str(p) for p in err["loc"]).upper()
            typer.echo(f"invalid setting {name}: {err['msg']}", err=True)
        raise typer.Exit(2)
    width = max(len(k) for k in settings.public_dict())
    typer.echo("equigq serve: settings (EQUIGQ_* environment variables)")
    for k, v in settings.public_dict().items():
        typer.echo(f"  {k.upper():<{width}}  {v}")
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    run(create_app(settings), settings, host=host, port=port, access_log=access_log)

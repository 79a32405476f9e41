"""``python -m forcelang.tracking_ui --port 5000``: the MLflow UI on the project's tracking store (``make mlflow-ui``).

Where it sits: reads what ``forcelang.tracking`` wrote (``<repo>/mlflow.db``, ``<repo>/mlartifacts/``); the
pipeline never needs it. Stage runs store their artifacts under ``mlartifacts/`` as ``file://`` URIs, which the
server reads directly; experiments created from the UI get ``mlflow-artifacts:/`` URIs served from the same folder.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import typer

from forcelang.tracking import ARTIFACTS_DIR, STORE_FILE, repo_root
from forcelang.tracking_store import follow_move_or_warn


def server_command(*, root: Path, host: str = "127.0.0.1", port: int = 5000, workers: int = 1) -> list[str]:
    """The ``mlflow server`` command line for the store of the repository at ``root``."""
    return [
        sys.executable, "-m", "mlflow", "server",
        "--host", host,
        "--port", str(port),
        "--workers", str(workers),
        "--backend-store-uri", f"sqlite:///{root / STORE_FILE}",
        "--artifacts-destination", str(root / ARTIFACTS_DIR),
    ]


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def serve(
    port: int = typer.Option(5000, "--port", help="Port to serve the UI on."),
    host: str = typer.Option("127.0.0.1", "--host", help="Interface to bind (default: loopback only)."),
    workers: int = typer.Option(1, "--workers", help="Number of server worker processes."),
) -> None:
    """Serve the MLflow UI on this repository's tracking store; the server takes this process over."""
    root = repo_root()
    (root / ARTIFACTS_DIR).mkdir(exist_ok=True)
    follow_move_or_warn(root / STORE_FILE)  # a moved or copied project: its own folder's artifacts
    if os.environ.get("MLFLOW_TRACKING_URI"):
        typer.echo(f"note: MLFLOW_TRACKING_URI={os.environ['MLFLOW_TRACKING_URI']} is set, so stages log there, "
                   f"not to this UI's store {root / STORE_FILE}", err=True)
    typer.echo(f"MLflow UI: http://{host}:{port}  (store {root / STORE_FILE}; Ctrl-C stops it)")
    sys.stdout.flush()
    command = server_command(root=root, host=host, port=port, workers=workers)
    os.execv(command[0], command)  # the server takes this process over: Ctrl-C and signals reach it directly


def main(argv: list[str] | None = None) -> None:
    app(argv, prog_name="python -m forcelang.tracking_ui")


if __name__ == "__main__":
    main()

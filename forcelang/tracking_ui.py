"""``python -m forcelang.tracking_ui --port 5000``: the MLflow UI on the project's tracking store (``make mlflow-ui``).

Where it sits: reads what ``forcelang.tracking`` wrote (``<repo>/mlflow.db``, ``<repo>/mlartifacts/``); the
pipeline never needs it. Stage runs store their artifacts under ``mlartifacts/`` as ``file://`` URIs, which the
server reads directly; experiments created from the UI get ``mlflow-artifacts:/`` URIs served from the same folder.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from forcelang.tracking import ARTIFACTS_DIR, STORE_FILE, repo_root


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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m forcelang.tracking_ui", description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=5000)
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default: loopback only)")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    root = repo_root()
    (root / ARTIFACTS_DIR).mkdir(exist_ok=True)
    if os.environ.get("MLFLOW_TRACKING_URI"):
        print(f"note: MLFLOW_TRACKING_URI={os.environ['MLFLOW_TRACKING_URI']} is set, so stages log there, "
              f"not to this UI's store {root / STORE_FILE}", file=sys.stderr)
    print(f"MLflow UI: http://{args.host}:{args.port}  (store {root / STORE_FILE}; Ctrl-C stops it)", flush=True)
    command = server_command(root=root, host=args.host, port=args.port, workers=args.workers)
    os.execv(command[0], command)  # the server takes this process over: Ctrl-C and signals reach it directly


if __name__ == "__main__":
    main()

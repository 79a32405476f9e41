"""Benchmark: what a no-op costs with the full protocol's outputs present (`dvc repro` and `dvc status`).

Builds a copy of the project in a scratch folder (its own git repository; ``.sbert`` linked), runs the full protocol
there once with one epoch per neural fit (the same stages, settings, splits and output files as ``make repro``,
minutes instead of an hour; tracking on, into the copy's own ``mlflow.db``), then times ``--repeats`` runs of
``dvc repro`` (nothing to do) and ``dvc status``, and prints each run, the best and the number of files DVC
tracks. Keep the copy with ``--keep PATH`` to look at it.

    python -m bench.bench_noop [--repeats 3] [--keep /tmp/noop]
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import typer
import yaml

from forcelang import io
from forcelang.models import declared

REPO = Path(__file__).resolve().parents[1]


def copy_project(dest: Path, params: dict) -> None:
    """The files ``git ls-files`` lists, with ``params`` as params.yaml, in a fresh git repository."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, check=True, capture_output=True).stdout
    for name in filter(None, files.decode().split("\0")):
        source = REPO / name
        if source.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / name)
    (dest / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False), encoding="utf-8")
    if (REPO / ".sbert").exists():
        (dest / ".sbert").symlink_to(REPO / ".sbert")
    for command in (["git", "init", "-q"], ["git", "add", "-A"],
                    ["git", "-c", "user.name=bench", "-c", "user.email=bench@localhost", "commit", "-qm", "copy"]):
        subprocess.run(command, cwd=dest, check=True)


def timed(command: list[str], cwd: Path, env: dict) -> float:
    start = time.perf_counter()
    subprocess.run(command, cwd=cwd, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main(
    repeats: int = typer.Option(3, "--repeats", help="timed runs of each command"),
    keep: Optional[Path] = typer.Option(None, "--keep", help="build the copy here and keep it (must not exist)"),
) -> None:
    params = io.load_params()
    for name in declared(params):
        if "epochs" in params[name]:
            params[name]["epochs"] = 1
    folder = keep or Path(tempfile.mkdtemp(prefix="forcelang-noop-"))
    folder.mkdir(parents=True, exist_ok=bool(keep is None))
    dvc = str(Path(sys.executable).with_name("dvc"))
    # the stages' `python` and `dvc` are this interpreter's (the venv's) on PATH
    env = {**os.environ, "FORCELANG_QUIET": "1",
           "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])}
    try:
        copy_project(folder, params)
        start = time.perf_counter()
        subprocess.run([dvc, "repro", "--quiet"], cwd=folder, env=env, check=True)
        print(f"full protocol with 1 epoch per fit: {time.perf_counter() - start:.0f} s "
              f"({sum(1 for p in folder.rglob('*') if p.is_file() and '.git' not in p.parts)} files in the copy)")
        for command in (["repro"], ["status"]):
            runs = [timed([dvc, *command], folder, env) for _ in range(repeats)]
            print(f"no-op dvc {command[0]:6}: " + ", ".join(f"{s:.2f}" for s in runs) + f" s (best {min(runs):.2f} s)")
    finally:
        if keep is None:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    typer.run(main)

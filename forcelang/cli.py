"""The ``forcelang`` command: simulate, validate, import-pickles, add-participant, translate, describe."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)


@app.command()
def simulate(
    out: Path = typer.Argument(..., help="Folder to write participant folders into (created)."),
    participants: int = typer.Option(10, "--participants", "-n", help="Number of simulated participants."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives byte-identical files."),
) -> None:
    """Write a simulated study in the raw layout (SPEC §2)."""
    from forcelang.simulate import simulate_study

    folders = simulate_study(out, participants=participants, seed=seed)
    typer.echo(f"wrote {len(folders)} participant folders to {out}")


@app.command()
def validate(path: Path = typer.Argument(..., help="A participant folder or a raw root of participant folders.")) -> None:
    """Check raw participant data without running the pipeline; lists every problem and exits 1 if any."""
    from forcelang.rawdata import validate_path

    problems = validate_path(path)
    if problems:
        for p in problems:
            typer.echo(str(p), err=True)
        typer.echo(f"{len(problems)} problem(s) found in {path}", err=True)
        raise typer.Exit(1)
    typer.echo(f"{path}: OK")


@app.command("import-pickles")
def import_pickles(
    src: Path = typer.Argument(..., help="Folder of the authors' per-trial pickle files (searched recursively)."),
    dest: Path = typer.Argument(..., help="Raw root to write participant folders into."),
) -> None:
    """Convert the authors' per-trial pickle release into the raw layout."""
    from forcelang.rawdata import import_pickles as _import

    folders = _import(src, dest)
    typer.echo(f"wrote {len(folders)} participant folder(s) to {dest}")


def main(argv: Optional[List[str]] = None) -> None:
    app(argv)


if __name__ == "__main__":
    main()

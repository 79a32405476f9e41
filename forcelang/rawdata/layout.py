"""The raw layout's names: the two files of a participant folder, and which folders of a raw root are participants.

Where it sits: under every reader of a raw root. It imports nothing heavier than :mod:`pathlib`, so that what only
needs to list or digest the files (the tracking store's data fingerprint, the manifest check) does not pay for the
validation machinery's imports.
"""

from __future__ import annotations

from pathlib import Path

TRIALS, FORCES = "trials.csv", "forces.csv"


def participant_folders(path: str | Path) -> list[Path]:
    """The participant folders under ``path``: ``path`` itself if it holds raw CSVs or no subfolders, else its
    (non-hidden) subfolders, sorted by name."""
    path = Path(path)
    if not path.is_dir() or (path / TRIALS).exists() or (path / FORCES).exists():
        return [path]
    subfolders = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    return subfolders or [path]

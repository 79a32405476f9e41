"""Adding one participant's recordings to the raw folder (``forcelang add-participant``).

Where it sits: at the very start of the data flow, beside ``forcelang simulate`` and ``import-pickles``:
``SRC -> validate -> data/raw/<id>/{trials,forces}.csv``; the next ``dvc repro`` reruns the pipeline from ``ingest``
because ``data.raw_dir`` is one of its deps. SRC is a participant folder in the raw layout (SPEC §2) or a folder of
the authors' per-trial pickles for one user (converted by :func:`forcelang.rawdata.import_pickles` into a scratch
folder first). Every check runs before anything is written (the ingest validator, the id, duplicates of an
existing participant's trials) and all findings are raised together as one :class:`RawDataError`; the copy is
staged beside the raw folder and renamed into place, so the raw folder never holds a half-copied participant.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from forcelang.rawdata import (
    FORCES, TRIALS, Problem, RawDataError, import_pickles, participant_folders, participant_trial_hashes,
    read_participant,
)

PICKLE_SUFFIXES = (".pkl", ".pickle")
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_NUMBERED = re.compile(r"p(\d+)")


@dataclass(frozen=True)
class Added:
    """A participant copied into the raw folder."""

    participant: str
    folder: Path
    trials: int


def next_free_id(raw_dir: str | os.PathLike) -> str:
    """``pNN`` one above the highest numbered ``pNN`` folder in ``raw_dir`` (``p00`` when there is none)."""
    raw_dir = Path(raw_dir)
    numbers = [int(m.group(1)) for p in (raw_dir.iterdir() if raw_dir.is_dir() else ())
               if p.is_dir() and (m := _NUMBERED.fullmatch(p.name))]
    return f"p{max(numbers, default=-1) + 1:02d}"


def add_participant(
    src: str | os.PathLike, raw_dir: str | os.PathLike, *, participant_id: str | None = None
) -> Added:
    """Validate ``src`` and copy it to ``raw_dir/<participant_id>`` (default: :func:`next_free_id`).

    Raises :class:`RawDataError` listing every problem (invalid files, an id that exists or is not a plain folder
    name, trials identical to an existing participant's); ``raw_dir`` is untouched then.
    """
    src, raw_dir = Path(src), Path(raw_dir)
    participant_id = participant_id or next_free_id(raw_dir)
    with tempfile.TemporaryDirectory(prefix="forcelang-add-") as scratch:
        folder, problems = _participant_folder(src, Path(scratch))
        target = raw_dir / participant_id
        problems += _id_problems(participant_id, target)
        if folder is not None:
            problems += _duplicate_problems(folder, raw_dir)
        if problems:
            raise RawDataError(problems, summary=f"problem(s) in {src}; nothing was copied to {raw_dir}")
        table, _ = read_participant(folder)
        _copy_atomically(folder, target)
    return Added(participant=participant_id, folder=target, trials=len(table))


def _participant_folder(src: Path, scratch: Path) -> tuple[Path | None, list[Problem]]:
    """The raw-layout folder to add (``src`` itself, or its pickles converted under ``scratch``) and its problems."""
    if not src.is_dir():
        what = "not a folder" if src.exists() else "no such folder"
        return None, [Problem(str(src), None, None, f"{what}: expected a participant folder holding {TRIALS} and "
                                                    f"{FORCES}, or the pickle files of one user")]
    has_csv = (src / TRIALS).exists() or (src / FORCES).exists()
    pickles = [] if has_csv else [p for p in src.rglob("*") if p.suffix in PICKLE_SUFFIXES and p.is_file()]
    if pickles:
        try:
            folders = import_pickles(src, scratch / "import")
        except RawDataError as err:
            return None, err.problems
        if len(folders) != 1:
            users = ", ".join(f.name for f in folders)
            return None, [Problem(str(src), None, None, f"pickles of {len(folders)} users ({users}): expected the "
                                                        "pickle files of one user; add one participant at a time")]
        folder = folders[0]
    else:
        subfolders = sorted(p.name for p in src.iterdir() if p.is_dir() and not p.name.startswith("."))
        if not has_csv and subfolders:
            return None, [Problem(str(src), None, None, f"expected one participant folder holding {TRIALS} and "
                                                        f"{FORCES}, found subfolders {', '.join(subfolders[:5])}: "
                                                        "add one participant at a time")]
        folder = src
    _, problems = read_participant(folder)
    return folder, problems


def _id_problems(participant_id: str, target: Path) -> list[Problem]:
    if not _ID.fullmatch(participant_id):
        return [Problem(str(target), None, None, f"participant id {participant_id!r}: expected a plain folder name "
                                                 "(letters, digits, '_', '-', '.'; not starting with '.')")]
    if target.exists():
        return [Problem(str(target), None, None, f"participant {participant_id!r} exists in {target.parent}: "
                                                 f"choose another --id (next free: {next_free_id(target.parent)})")]
    return []


def _duplicate_problems(folder: Path, raw_dir: Path) -> list[Problem]:
    """One problem per existing participant sharing a trial (same labels and samples) with ``folder``."""
    new = participant_trial_hashes(folder)
    if not new or not raw_dir.is_dir() or not any(raw_dir.iterdir()):
        return []
    problems = []
    for existing in participant_folders(raw_dir):
        shared = new & participant_trial_hashes(existing)
        if shared:
            problems.append(Problem(str(folder), None, None, f"duplicates participant {existing.name!r}: {len(shared)} "
                                                             f"of its {len(new)} valid trials are identical to trials "
                                                             f"in {existing}"))
    return problems


def _copy_atomically(folder: Path, target: Path) -> None:
    """Copy the two CSV files of ``folder`` to ``target`` through a staging folder beside the raw folder.

    Staging outside the raw folder keeps DVC (and any concurrent ``ingest``) from ever seeing a partial participant.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".add-{target.name}-", dir=target.parent.parent))
    try:
        staged = staging / target.name
        staged.mkdir()
        for name in (TRIALS, FORCES):
            shutil.copy2(folder / name, staged / name)
        os.rename(staged, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- what will rerun


def find_repo(start: str | os.PathLike | None = None) -> Path | None:
    """The nearest folder at or above ``start`` (default: the working directory) holding ``dvc.yaml``."""
    start = Path(start or Path.cwd()).resolve()
    return next((f for f in (start, *start.parents) if (f / "dvc.yaml").is_file()), None)


def dvc_status(repo: Path | None) -> dict[str, list] | str:
    """``dvc status --json`` of ``repo`` as ``{stage: [changes]}``, or a sentence saying why it is not available."""
    if repo is None:
        return "no DVC project (dvc.yaml) at or above the working directory, so nothing to rerun is known"
    beside = Path(sys.executable).parent / "dvc"  # the venv's dvc, when the venv is not activated
    dvc = shutil.which("dvc") or (str(beside) if beside.is_file() else None)
    if dvc is None:
        return "dvc is not installed here; run `dvc status` where it is to see what will rerun"
    try:
        done = subprocess.run([dvc, "status", "--json"], cwd=repo, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.SubprocessError) as err:
        return f"`dvc status` could not run in {repo}: {err}"
    if done.returncode != 0:
        detail = (done.stderr.strip().splitlines() or ["no message"])[-1]
        return f"`dvc status` failed in {repo}: {detail}"
    try:
        return json.loads(done.stdout or "{}")
    except json.JSONDecodeError:
        return f"`dvc status` in {repo} gave no JSON: {done.stdout.strip()[:200]}"


def describe_status(status: dict[str, list] | str, *, shown: int = 3) -> list[str]:
    """Lines for the user: each stage ``dvc status`` reports, with up to ``shown`` of its changes."""
    if isinstance(status, str):
        return [status]
    if not status:
        return ["dvc status: everything is up to date (is data.raw_dir tracked as a dep of ingest?)"]
    lines = ["dvc status: `dvc repro` will rerun these stages, and every stage downstream of them:"]
    for stage, changes in status.items():
        reasons: list[tuple[str, str]] = []  # (kind of change, what changed)
        for change in changes:
            for kind, items in (change.items() if isinstance(change, dict) else [("", str(change))]):
                items = items if isinstance(items, dict) else {str(items): ""}
                reasons += [(kind, f"{path} ({state})" if state else str(path)) for path, state in items.items()]
        text = ", ".join(f"{kind}: {what}" if i == 0 or reasons[i - 1][0] != kind else what
                         for i, (kind, what) in enumerate(reasons[:shown]))
        more = f" (+{len(reasons) - shown} more)" if len(reasons) > shown else ""
        lines.append(f"  {stage}: {text or 'changed'}{more}")
    return lines

"""Adding one participant's recordings to the raw folder (``forcelang add-participant``).

Where it sits: at the very start of the data flow, beside ``forcelang simulate`` and ``import-pickles``:
``SRC -> validate -> data/raw/<id>/{trials,forces}.csv``; the next ``dvc repro`` reruns the pipeline from ``ingest``
because ``data.raw_dir`` is one of its deps. SRC is a participant folder in the raw layout (docs/method.md §2) or a folder of
the authors' per-trial pickles for one user (converted by :func:`forcelang.rawdata.import_pickles` into a scratch
folder first).

One run at a time per raw folder (an exclusive ``flock`` on ``<raw>/.add-participant.lock``; a second run waits and
then sees the first one's participant). Under the lock: staging folders a killed run left are removed, SRC is copied
into a staging folder inside the raw folder (``<raw>/.staging-*``: same filesystem, so the final ``rename`` is atomic
even when the raw folder is a mount point; ingest skips dot folders and ``.dvcignore`` hides them from DVC), and that
copy, not SRC, is what is validated (the ingest validator, the id, duplicates of an existing participant's trials)
and renamed to ``<raw>/<id>``. So the raw folder holds the participant complete or not at all, even after a
``kill -9``, and what lands is exactly what was validated. All findings are raised together as one
:class:`RawDataError`; a clean folder that only collides with the raw folder (id taken, trials already there) as a
one-line :class:`ParticipantConflict`. A file of SRC that is not a regular file (a symbolic link, which could point
at any file of the system; a FIFO, which would block the read; a device) is refused by name before anything of SRC
is read or staged.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from contextlib import contextmanager, suppress
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

from forcelang.rawdata import (
    FORCES, TRIALS, NotRegularFile, Problem, RawDataError, import_pickles, open_regular, participant_folders,
    participant_trial_hashes, read_participant, special_file_problems,
)

PICKLE_SUFFIXES = (".pkl", ".pickle")
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_NUMBERED = re.compile(r"p(\d+)")
#: Inside the raw folder; dot names, so ingest (``participant_folders``) skips them and ``.dvcignore`` lists them.
STAGING_PREFIX = ".staging-"
LOCK_NAME = ".add-participant.lock"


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


class ParticipantConflict(RawDataError):
    """The raw folder already holds this participant: its id is taken, or its trials are there under another id.

    Raised only when the source itself is valid. Its message is one line, the conflicts joined by ``"; "``; the CLI
    prints one ``error:`` line per conflict, as for any :class:`RawDataError`, and exits 1."""

    def __init__(self, problems: list[Problem], raw_dir: Path) -> None:
        super().__init__(problems, summary=f"conflict(s) with {raw_dir}; nothing was copied to {raw_dir}")
        self.line = "; ".join(str(p) for p in self.problems) + f"; nothing was copied to {raw_dir}"

    def __str__(self) -> str:
        return self.line


def add_participant(
    src: str | os.PathLike, raw_dir: str | os.PathLike, *, participant_id: str | None = None
) -> Added:
    """Validate ``src`` and add it as ``raw_dir/<participant_id>`` (default: :func:`next_free_id`).

    Waits for any other run on ``raw_dir``, removes staging folders a killed run left, copies ``src`` into a staging
    folder inside ``raw_dir``, validates that copy and renames it into place. Raises :class:`ParticipantConflict`
    (one line) when the only problems are an id that exists or trials identical to an existing participant's, else
    :class:`RawDataError` listing every problem (invalid files, an id that is not a plain folder name, ...);
    ``raw_dir`` holds no new participant then (it is created if missing).
    """
    src, raw_dir = Path(src), Path(raw_dir)
    raw_dir.mkdir(parents=True, exist_ok=True)
    with _exclusive(raw_dir / LOCK_NAME), tempfile.TemporaryDirectory(prefix="forcelang-add-") as scratch:
        remove_stale_staging(raw_dir)
        participant_id = participant_id or next_free_id(raw_dir)
        target = raw_dir / participant_id
        folder, problems = _participant_folder(src, Path(scratch))
        conflicts = _id_problems(participant_id, target)
        staging = None
        try:
            if folder is not None:
                name = participant_id if _ID.fullmatch(participant_id) else "new"
                staging = raw_dir / f"{STAGING_PREFIX}{name}-{os.getpid()}"  # none is left: stale ones are gone
                staging.mkdir()
                _copy_into(folder, staging)
                table, found = read_participant(staging)  # the copy is what is checked, and what lands
                shown = str(src) if folder == src else f"{src} (converted from pickles)"
                problems += [replace(p, file=p.file.replace(str(staging), shown, 1), participant=participant_id)
                             for p in found]
                conflicts += _duplicate_problems(staging, raw_dir, shown)
            if problems:
                raise RawDataError(problems + conflicts, summary=f"problem(s) in {src}; nothing was copied to "
                                                                 f"{raw_dir}")
            if conflicts:
                raise ParticipantConflict(conflicts, raw_dir)
            _rename(staging, target, raw_dir)
        finally:
            if staging is not None:
                shutil.rmtree(staging, ignore_errors=True)
    return Added(participant=participant_id, folder=target, trials=len(table))


def remove_stale_staging(raw_dir: Path) -> list[Path]:
    """Remove the staging folders of runs that were killed (call it holding the lock: then none is in use)."""
    stale = sorted(p for p in raw_dir.glob(f"{STAGING_PREFIX}*") if p.is_dir() and not p.is_symlink())
    for folder in stale:
        shutil.rmtree(folder)
    return stale


@contextmanager
def _exclusive(lock: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock`` (waiting for the holder); the file is removed on release.

    A waiter may wake on a file its holder just removed, so it locks again until the file it holds is the one at
    ``lock`` (the same inode). The kernel drops the lock of a killed process; its file is then reused.
    """
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            if os.path.samestat(os.fstat(fd), os.stat(lock)):
                break
        except FileNotFoundError:
            pass
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    try:
        yield
    finally:
        with suppress(FileNotFoundError):
            os.unlink(lock)
        os.close(fd)


def _copy_into(folder: Path, staging: Path) -> None:
    """Copy the CSV files of ``folder`` into ``staging``, flushed to disk (a crash after the rename keeps them).

    Only regular files are copied, opened without following a link or waiting on a FIFO: one swapped in since
    :func:`_participant_folder` looked raises :class:`RawDataError`, nothing of it copied. A missing one is left
    to the validation of the copy."""
    for name in (TRIALS, FORCES):
        try:
            source = os.fdopen(open_regular(folder / name), "rb")
        except FileNotFoundError:
            continue
        except NotRegularFile as err:
            raise RawDataError([Problem(str(folder / name), None, None, f"{err.kind}: expected a regular file; it "
                                        "was not read")], summary=f"problem(s) in {folder}; nothing was copied to "
                                                                  f"{staging.parent}") from None
        with source, open(staging / name, "wb") as target:
            shutil.copyfileobj(source, target)
        _fsync(staging / name)


def _rename(staging: Path, target: Path, raw_dir: Path) -> None:
    """Move the validated copy into place in one step (both inside ``raw_dir``: one filesystem)."""
    try:
        os.rename(staging, target)
    except OSError as err:
        if err.errno not in (errno.EEXIST, errno.ENOTEMPTY):
            raise
        raise ParticipantConflict([Problem(str(target), None, None, f"participant {target.name!r} appeared in "
                                           f"{raw_dir} while it was being added (not by add-participant)")],
                                  raw_dir) from None
    _fsync(raw_dir)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _participant_folder(src: Path, scratch: Path) -> tuple[Path | None, list[Problem]]:
    """The raw-layout folder to copy (``src`` itself, or its pickles converted under ``scratch``), or None and why
    there is none."""
    if not src.is_dir():
        what = "not a folder" if src.exists() else "no such folder"
        return None, [Problem(str(src), None, None, f"{what}: expected a participant folder holding {TRIALS} and "
                                                    f"{FORCES}, or the pickle files of one user")]
    has_csv = os.path.lexists(src / TRIALS) or os.path.lexists(src / FORCES)  # a link or FIFO counts: refused
    pickles = [] if has_csv else [p for p in src.rglob("*") if p.suffix in PICKLE_SUFFIXES and not p.is_dir()]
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
        if not has_csv:  # nothing to copy: the folder's own problems (empty, missing files)
            return None, read_participant(src)[1]
        if special_file_problems(src):  # refused by name, unread; the other file's problems are listed too
            return None, read_participant(src)[1]
        folder = src
    return folder, []


def _id_problems(participant_id: str, target: Path) -> list[Problem]:
    if not _ID.fullmatch(participant_id):
        return [Problem(str(target), None, None, f"participant id {participant_id!r}: expected a plain folder name "
                                                 "(letters, digits, '_', '-', '.'; not starting with '.')")]
    if target.exists():
        return [Problem(str(target), None, None, f"participant {participant_id!r} exists in {target.parent}: "
                                                 f"choose another --id (next free: {next_free_id(target.parent)})")]
    return []


def _duplicate_problems(staged: Path, raw_dir: Path, shown: str) -> list[Problem]:
    """One problem per existing participant sharing a trial (same labels and samples) with ``staged``."""
    new = participant_trial_hashes(staged)
    if not new:
        return []
    problems = []
    for existing in participant_folders(raw_dir):
        shared = new & participant_trial_hashes(existing) if existing != raw_dir else set()
        if shared:
            problems.append(Problem(shown, None, None, f"duplicates participant {existing.name!r}: {len(shared)} of "
                                                       f"its {len(new)} valid trials are identical to trials in "
                                                       f"{existing}"))
    return problems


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

"""Load a raw root: every participant folder under ``data/raw`` validated and assembled into the trials table.

Where it sits: ``raw -> ingest -> normalize -> ...``; the ``ingest`` stage calls :func:`load_raw` and writes its
table to ``data/interim/trials.parquet`` and its problems (:func:`issues_frame`) to ``reports/ingest_issues.csv``.
Validation itself is :mod:`forcelang.rawdata.validation`; this module decides what a problem costs (the trial, or the
whole participant) and raises :class:`RawDataError` when data may not go on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from forcelang.rawdata.layout import participant_folders
from forcelang.rawdata.manifest import MANIFEST, check_manifest
from forcelang.rawdata.validation import (
    FORCES, TRIALS, CheckedParticipant, Problem, check_participant, limits,
)
from forcelang.schemas import SAMPLE_COLUMNS

TABLE_COLUMNS: tuple[str, ...] = (
    "participant", "procedure", "trial", "phrase", "modifier", "direction", *SAMPLE_COLUMNS,
)
ISSUE_COLUMNS: tuple[str, ...] = ("participant", "procedure", "trial", "file", "row", "column", "problem")


class RawDataError(Exception):
    """Raw data that does not meet the contract; ``problems`` holds every finding of the pass. ``summary`` follows
    their count in the message's first line (``"problem(s) in x.csv; nothing was written"``: what the problems are
    in, then, after ``"; "``, what was done about them). ``skippable``: whether ``data.on_invalid: skip`` would get
    past them (not for files that differ from the manifest)."""

    def __init__(self, problems: list[Problem], *, summary: str = "problem(s) in the raw data",
                 skippable: bool = True) -> None:
        self.problems = list(problems)
        self.summary = summary
        self.skippable = skippable
        lines = [f"{len(self.problems)} {summary}:"] + [str(p) for p in self.problems]
        super().__init__("\n".join(lines))


def issues_frame(problems: list[Problem]) -> pd.DataFrame:
    """The ``reports/ingest_issues.csv`` table: one row per problem, columns :data:`ISSUE_COLUMNS`."""
    frame = pd.DataFrame(
        [(p.participant, p.procedure, p.trial, p.file, p.row, p.column, p.message) for p in problems],
        columns=list(ISSUE_COLUMNS),
    )
    return frame.astype({"trial": "Int64", "row": "Int64"})


# ---------------------------------------------------------------------------------------- one participant folder


def _assemble(checked: CheckedParticipant) -> pd.DataFrame:
    """The trials of one folder with no problem, in the trials.parquet layout.

    Works on arrays (no merge or sort of the whole forces table): each sample's position among the kept trials,
    ordered by (procedure, trial), then a stable argsort keeps each trial's samples in file order."""
    if checked.trials is None or checked.forces is None or any(p.trial is None for p in checked.problems):
        return _empty_table()
    bad = {(p.procedure, p.trial) for p in checked.problems}
    trials = checked.trials[[key not in bad for key in zip(checked.trials["procedure"], checked.trials["trial"])]]
    if trials.empty:
        return _empty_table()
    trials = trials.sort_values(["procedure", "trial"]).reset_index(drop=True)
    forces = checked.forces
    procedures = sorted(set(trials["procedure"]))
    ids = np.unique(trials["trial"].to_numpy(dtype=np.int64))

    def key(procedure: pd.Series, trial: np.ndarray) -> np.ndarray:
        """(procedure, trial) as one int64 ordered as the pair; -1 for a pair not among the kept trials'."""
        code = pd.Categorical(procedure, categories=procedures).codes.astype(np.int64)
        at = np.clip(np.searchsorted(ids, trial), 0, len(ids) - 1)
        return np.where((code >= 0) & (ids[at] == trial), code * len(ids) + at, -1)

    wanted = key(trials["procedure"], trials["trial"].to_numpy(dtype=np.int64))
    sample = key(forces["procedure"], forces["trial"].to_numpy(dtype=np.int64))
    position = np.searchsorted(wanted, sample)
    position[(sample < 0) | (wanted[np.clip(position, 0, len(wanted) - 1)] != sample)] = -1
    del sample
    order = np.flatnonzero(position >= 0)
    order = order[np.argsort(position[order], kind="stable")]
    bounds = np.searchsorted(position[order], np.arange(1, len(trials)))
    table = trials.assign(participant=checked.participant)
    for column in SAMPLE_COLUMNS:
        table[column] = np.split(forces[column].to_numpy(dtype=np.float64)[order], bounds)
    return table[list(TABLE_COLUMNS)]


def _empty_table() -> pd.DataFrame:
    table = pd.DataFrame({c: pd.Series(dtype=str) for c in TABLE_COLUMNS})
    table["trial"] = table["trial"].astype(np.int64)
    for column in SAMPLE_COLUMNS:
        table[column] = pd.Series(dtype=object)
    return table


def read_participant(folder: str | Path, *, duration: float | None = None,
                     max_force: float | None = None) -> tuple[pd.DataFrame, list[Problem]]:
    """The folder's valid trials (trials.parquet layout, ordered by procedure, trial) and its problems;
    ``duration``, ``max_force``: see :func:`forcelang.rawdata.validation.limits`."""
    checked = check_participant(folder, duration=duration, max_force=max_force)
    return _assemble(checked), checked.problems


# ------------------------------------------------------------------------------------------------- raw roots


def validate_path(path: str | Path, *, duration: float | None = None,
                  max_force: float | None = None) -> list[Problem]:
    """Every problem of a participant folder or of a raw root of participant folders; ``duration`` (T,
    ``preprocess.duration``) and ``max_force`` (``data.max_force_newtons``) bound what is plausible (default: the
    project's params, see :func:`forcelang.rawdata.validation.limits`)."""
    path = Path(path)
    if not path.exists():
        return [Problem(str(path), None, None, "no such folder: expected a participant folder or a raw root")]
    if path.is_dir() and not any(path.iterdir()):
        return [Problem(str(path), None, None, f"empty folder: expected {TRIALS} and {FORCES}, or participant "
                                               "subfolders holding them")]
    bounds = limits(duration, max_force)
    return check_manifest(path) + [p for folder in participant_folders(path)
            for p in check_participant(folder, duration=bounds.duration, max_force=bounds.max_force).problems]


def load_raw(raw_dir: str | Path, *, on_invalid: str = "fail", duration: float | None = None,
             max_force: float | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """All valid trials under ``raw_dir`` (ordered by participant, procedure, trial) and the issues table.

    ``on_invalid="fail"`` raises :class:`RawDataError` listing every problem; ``"skip"`` drops the trials with a
    problem (the whole participant for a problem not tied to one trial, e.g. a missing file or bad header) and
    returns the problems as the issues table. Raises too when nothing valid is left, and, whatever ``on_invalid``,
    before any data is read when a file listed in ``raw_dir``'s ``SHA256SUMS`` is missing or altered
    (:mod:`forcelang.rawdata.manifest`). ``duration`` (T,
    ``preprocess.duration``) and ``max_force`` (``data.max_force_newtons``): the plausibility bounds (a trial
    starting at or after T, a force beyond max_force: a problem like any other); the ingest stage passes its params,
    None takes the project's (:func:`forcelang.rawdata.validation.limits`). What ``skip`` keeps, normalize and
    resample accept, for every ``preprocess.normalize`` and ``trim``.
    """
    if on_invalid not in ("fail", "skip"):
        raise ValueError(f"data.on_invalid must be 'fail' or 'skip', found {on_invalid!r}")
    raw_dir = Path(raw_dir)
    if altered := check_manifest(raw_dir):
        raise RawDataError(altered, summary=f"file(s) differ from {raw_dir / MANIFEST}", skippable=False)
    bounds = limits(duration, max_force)
    problems = [] if raw_dir.is_dir() and any(raw_dir.iterdir()) else validate_path(raw_dir)
    tables = []
    for folder in [] if problems else participant_folders(raw_dir):
        checked = check_participant(folder, duration=bounds.duration, max_force=bounds.max_force)
        problems += checked.problems
        tables.append(_assemble(checked))
        untied = sum(p.trial is None for p in checked.problems)
        if untied and on_invalid == "skip":
            problems.append(Problem(str(folder), None, None, f"participant skipped: {untied} problem(s) above "
                                    "are not tied to a single trial", checked.participant))
    if problems and on_invalid == "fail":
        raise RawDataError(problems)
    table = pd.concat(tables, ignore_index=True) if tables else _empty_table()
    if table.empty:
        raise RawDataError(problems or [Problem(str(raw_dir), None, None, "no trials found")],
                           summary="problem(s), and no valid trial is left")
    return table.reset_index(drop=True), issues_frame(problems)

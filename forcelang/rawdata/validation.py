"""Validate raw CSV tables (docs/method.md §2): one participant folder's ``trials.csv`` and ``forces.csv``, or one forces
table on its own.

Where it sits: the first step of ``raw -> ingest -> normalize -> ...``. ``data/raw/<participant>/*.csv`` are checked
here and :mod:`forcelang.rawdata.loading` assembles the trials that pass into ``data/interim/trials.parquet``;
``forcelang describe`` checks a user's recording with :func:`read_forces`, the same forces-table validator.

Tables are read as text (:mod:`~forcelang.rawdata.csv_text`) and checked in one pass: the file itself (text, CSV,
header), every cell against ``forcelang.schemas`` (pandera, ``lazy=True``), then the rules that span rows
(:mod:`~forcelang.rawdata.plausibility`: time strictly increasing within a trial, plausible starts, units and forces)
and files (trials without samples, samples without a trial). Every finding is a :class:`Problem`
(:mod:`~forcelang.rawdata.problems`) naming the file, the 1-based line (the header is line 1), the column and what was
expected; files are only ever read.
"""

from __future__ import annotations

import csv
import difflib
import functools
import io
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pandas as pd
import pandera.pandas as pa

from forcelang.rawdata.csv_text import CHUNK_BYTES, Text, Unreadable, WholeText, as_trial, frame_text, text_pieces
from forcelang.rawdata.plausibility import (
    Limits, keys_of, limits, range_problems, runs, time_failures, trial_failures,
)
from forcelang.rawdata.problems import EXCERPT_CHARS, FAILURE_COLUMNS, Problem, also, excerpt, shown
from forcelang.rawdata.layout import FORCES, TRIALS, NotRegularFile, open_regular, special_kind
from forcelang.schemas import FORCES_COLUMNS, SAMPLE_COLUMNS, SCHEMAS, TRIALS_COLUMNS, VOCABULARY
from forcelang.vocab import compound_direction

__all__ = [
    "FORCES", "FORCES_LAYOUTS", "TRIALS", "CheckedParticipant", "Limits", "Problem", "check_participant", "limits",
    "read_forces", "special_file_problems", "validate_forces", "validate_participant",
]



@dataclass(frozen=True)
class _Layout:
    """What one kind of table holds: its columns, and the pandera schema of its cells."""

    columns: tuple[str, ...]
    schema: pa.DataFrameSchema

    @property
    def keyed(self) -> bool:
        """Whether rows name their trial (``procedure``, ``trial``)."""
        return "trial" in self.columns


_FORCES_SCHEMA = SCHEMAS[FORCES].to_schema()
_TRIALS_LAYOUT = _Layout(TRIALS_COLUMNS, SCHEMAS[TRIALS].to_schema())
#: ``forces``: a raw ``forces.csv`` (docs/method.md §2); ``recording``: the samples of one recording, ``t,fx,fy,fz``.
FORCES_LAYOUTS: dict[str, _Layout] = {
    "forces": _Layout(FORCES_COLUMNS, _FORCES_SCHEMA),
    "recording": _Layout(SAMPLE_COLUMNS, _FORCES_SCHEMA.remove_columns(["procedure", "trial"])),
}

TableData = str | bytes | pd.DataFrame


def _found(value: object) -> str:
    """A cell as a message quotes it: a bounded, escaped excerpt (:func:`excerpt`)."""
    return "an empty cell" if value == "" else excerpt(str(value))


def _suggest(column: str, value: str) -> str:
    """``; did you mean ...?`` for a word close to one of the column's vocabulary (none for a long cell)."""
    if len(value) > EXCERPT_CHARS:
        return ""
    choices = [c for c in VOCABULARY.get(column, ()) if c]
    if column == "direction":
        words = value.replace(" and ", "-").replace("_", "-").replace(" ", "-").split("-")
        if len(words) == 2:
            try:
                return f"; did you mean {compound_direction(*words)!r}?"
            except ValueError:
                pass
    close = difflib.get_close_matches(value.strip().lower(), choices, n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def _field_problems(file: str, layout: _Layout, text: Text) -> list[Problem]:
    """One problem per record with the wrong number of fields."""
    problems = []
    for line, fields in text.bad:
        unclosed = any("\n" in f or "\r" in f for f in fields)
        key = dict(zip(text.header, fields)) if layout.keyed else {}
        problems.append(Problem(
            file, line, None, f"expected {len(text.header)} comma-separated fields ({','.join(text.header)}), "
                              f"found {len(fields)}" + ("; a quote (\") opened on this row is never closed, so "
                                                        "the lines after it were read as one field" if unclosed
                                                        else ""),
            procedure=key.get("procedure") or None,
            trial=as_trial(key["trial"]) if "trial" in key else None,
        ))
    return problems


# ------------------------------------------------------------------------------------------ cell and row checks


def _cell_failures(layout: _Layout, text: Text) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """Failing cells of one table, one per cell, from pandera's failure cases; and the coerced table when no cell
    fails."""
    cells = text.cells
    try:
        return pd.DataFrame(columns=FAILURE_COLUMNS), layout.schema.validate(cells, lazy=True)
    except pa.errors.SchemaErrors as err:
        cases = err.failure_cases
    check = cases["check"].astype(str)
    cases = cases.assign(kind=np.where(check.str.startswith("coerce_dtype"), "coerce", check))
    cases = cases[cases["index"].notna() & ~check.str.startswith("dtype(")].astype({"index": int})
    uniqueness = cases["kind"] == "multiple_fields_uniqueness"
    # A cell that failed coercion also fails the checks after it: report it once, as the coercion failure.
    per_cell = (cases[~uniqueness].sort_values("kind", key=lambda k: k != "coerce", kind="stable")
                .drop_duplicates(["index", "column"]))
    failures = per_cell.assign(found=per_cell["failure_case"].astype(str), message=None)[FAILURE_COLUMNS]
    duplicated = np.sort(cases.loc[uniqueness, "index"].unique())
    if len(duplicated):
        trial = text.trials.astype(str).where(text.trials.notna(), cells["trial"])
        keys = (cells["procedure"].astype(str) + " trial " + trial).loc[duplicated]
        first_index = keys.groupby(keys).transform(lambda s: s.index[0])
        later = [(index, "trial", "duplicate", key, f"duplicate trial id: {shown(key)} is also on row "
                  f"{text.lines[first_index[index] - text.offset]}; expected each trial id once per procedure")
                 for index, key in keys.items() if index != first_index[index]]
        failures = pd.concat([failures, pd.DataFrame(later, columns=FAILURE_COLUMNS)], ignore_index=True)
    return failures, None


def _locate(failures: pd.DataFrame, lines: np.ndarray, procedure: np.ndarray | str, trial: np.ndarray,
            offset: int = 0) -> pd.DataFrame:
    """``failures`` with each record's line, procedure and trial (arrays by record number - ``offset``)."""
    at = failures["index"].to_numpy(dtype=int) - offset
    return failures.assign(line=lines[at], procedure=procedure[at] if not isinstance(procedure, str) else procedure,
                           trial=trial[at])



def _cell_message(layout: _Layout, column: str, kind: str, found: str) -> str:
    message = f"expected {layout.schema.columns[column].description}, found {_found(found)}"
    return message + (_suggest(column, found) if kind.startswith("isin") else "")


def _row_problems(file: str, layout: _Layout, failures: pd.DataFrame) -> list[Problem]:
    """One problem per (column, kind, trial) of located failures: the first failing row, the others listed after."""
    if failures.empty:
        return []
    failures = failures.sort_values("line", kind="stable")
    problems = []
    for _, group in failures.groupby(["column", "kind", "procedure", "trial"], sort=False, dropna=False):
        first = group.iloc[0]
        message = first["message"] or _cell_message(layout, first["column"], first["kind"], first["found"])
        trial, column = first["trial"], first["column"]
        problems.append(Problem(
            file, int(first["line"]), None if pd.isna(column) else str(column),
            message + also(group["line"].tolist(), len(group)),
            procedure=str(first["procedure"]) or None, trial=None if pd.isna(trial) else int(trial),
        ))
    return problems


@dataclass
class _Table:
    keys: pd.DataFrame | None  # None when the table could not be read; else its (procedure, trial) keys, see _keys
    coerced: pd.DataFrame | None  # rows that passed the cell checks, typed by the schema
    problems: list[Problem]
    records: int = 0  # well-formed records


_KEY_COLUMNS = ["procedure", "trial", "first", "last", "count"]


def _keys(text: Text) -> pd.DataFrame:
    """The (procedure, trial) keys of a piece's records with an integer trial id: first and last line, count."""
    ok = text.trials.notna().to_numpy()
    frame = pd.DataFrame({"procedure": text.cells["procedure"].to_numpy()[ok],
                          "trial": text.trials.to_numpy()[ok].astype(np.int64), "line": text.lines[ok]})
    return frame.groupby(["procedure", "trial"], sort=False)["line"].agg(
        first="min", last="max", count="size").reset_index()


def _compact(typed: pd.DataFrame) -> pd.DataFrame:
    """Typed rows with ``procedure`` as a categorical (two categories, not a string object per row)."""
    if "procedure" in typed:
        typed = typed.assign(procedure=pd.Categorical(typed["procedure"], categories=_PROCEDURES))
    return typed


_PROCEDURES = sorted(VOCABULARY["procedure"])


def _record_bound(data: TableData | Path) -> int:
    """At most this many records in ``data``: its line breaks plus one (a frame: its rows)."""
    if isinstance(data, pd.DataFrame):
        return len(data)
    if isinstance(data, Path):
        count = 1
        with os.fdopen(open_regular(data), "rb") as fh:
            while block := fh.read(4 * CHUNK_BYTES):
                count += block.count(b"\n")
        return count
    return data.count(b"\n" if isinstance(data, bytes) else "\n") + 1


class _Gather:
    """1-D arrays gathered into one, as :func:`numpy.concatenate` would: the first kept as it is; from the second
    on, copied into one array of ``bound()`` items (untouched pages cost no memory), so the pieces and the whole
    are never held at once."""

    def __init__(self, bound: Callable[[], int]) -> None:
        self._bound, self._first, self._whole, self._size = bound, None, None, 0

    def add(self, part: np.ndarray) -> None:
        if self._first is None and self._whole is None:
            self._first = part
            return
        if self._whole is None:
            first, self._first = self._first, None
            self._whole = np.empty(self._bound(), dtype=first.dtype)
            self._put(first)
        self._put(part)

    def _put(self, part: np.ndarray) -> None:
        if part.dtype != self._whole.dtype:
            raise TypeError(f"cannot gather {part.dtype} into {self._whole.dtype}")
        self._whole[self._size:self._size + len(part)] = part
        self._size += len(part)

    def result(self) -> np.ndarray:
        return self._first if self._whole is None else self._whole[:self._size]


class _Frames:
    """The typed rows of a table's pieces as one frame, as :func:`pandas.concat` would build it, each column
    gathered (:class:`_Gather`) as the pieces come: a forces table is not held twice, as pieces and as a whole."""

    def __init__(self, bound: Callable[[], int]) -> None:
        self._bound = bound
        self._frames: list[pd.DataFrame] = []
        self._columns: dict[str, _Gather] | None = None

    @staticmethod
    def _gatherable(dtype: object) -> bool:
        return isinstance(dtype, pd.CategoricalDtype) or (isinstance(dtype, np.dtype) and dtype.kind in "biuf")

    def add(self, typed: pd.DataFrame) -> None:
        if self._columns is not None:
            self._put(typed)
            return
        self._frames.append(typed)
        first = self._frames[0]
        if len(self._frames) == 2 and list(typed.columns) == list(first.columns) and \
                typed.dtypes.equals(first.dtypes) and all(self._gatherable(d) for d in first.dtypes):
            self._template = first.iloc[:0]
            self._index = _Gather(self._bound)
            self._columns = {c: _Gather(self._bound) for c in first.columns}
            for frame in self._frames:
                self._put(frame)
            self._frames = []

    def _put(self, typed: pd.DataFrame) -> None:
        if not typed.dtypes.equals(self._template.dtypes):
            raise TypeError(f"cannot gather columns {typed.dtypes.tolist()} into {self._template.dtypes.tolist()}")
        self._index.add(typed.index.to_numpy(dtype=np.int64))
        for column, gather in self._columns.items():
            values = typed[column]
            gather.add(values.cat.codes.to_numpy() if isinstance(values.dtype, pd.CategoricalDtype)
                       else values.to_numpy())

    def result(self) -> pd.DataFrame:
        if self._columns is None:
            return pd.concat(self._frames) if len(self._frames) > 1 else self._frames[0]
        index = self._index.result()
        if not len(index):
            return self._template
        columns = {}
        for column, gather in self._columns.items():
            dtype = self._template[column].dtype
            columns[column] = (pd.Categorical.from_codes(gather.result(), dtype=dtype)
                               if isinstance(dtype, pd.CategoricalDtype) else gather.result())
        consecutive = index[-1] - index[0] == len(index) - 1  # pd.concat gives a RangeIndex then
        return pd.DataFrame(columns, index=pd.RangeIndex(index[0], index[0] + len(index)) if consecutive
                            else pd.Index(index), copy=False)


def _check_pieces(pieces: Iterator[Text], file: str, layout: _Layout, limits: Limits,
                  bound: Callable[[], int] = lambda: 0) -> _Table:
    """``bound()``: at most this many records in all the pieces (asked once, on the second piece)."""
    problems: list[Problem] = []
    bound = functools.cache(bound)
    failures, summaries = [], []
    coerced, lines = _Frames(bound), _Gather(bound)
    for text in pieces:
        problems += _field_problems(file, layout, text)
        found, typed = _cell_failures(layout, text)
        if typed is None:
            # The rows left once the failing ones are gone pass the schema; validating them gives them its types.
            typed = layout.schema.validate(text.cells.drop(index=found["index"].unique()))
            procedure = text.cells["procedure"].to_numpy() if layout.keyed else ""
            failures.append(_locate(found, text.lines, procedure, text.trials.to_numpy(), text.offset))
        coerced.add(_compact(typed))
        lines.add(text.lines)
        if layout.keyed:
            summaries.append(_keys(text))
        del text
    forces = coerced.result()
    del coerced
    lines = lines.result()
    if "t" in layout.columns:
        keys = keys_of(forces, layout.keyed)
        starts = runs(keys)
        for found in (time_failures(lines, forces, layout.keyed, keys, starts),
                      trial_failures(forces, layout.keyed, keys, limits, starts)):
            if len(found):
                typed = forces.loc[found["index"]]
                procedure = typed["procedure"].to_numpy() if layout.keyed else ""
                trial = typed["trial"].to_numpy() if layout.keyed else np.full(len(found), None)
                failures.append(found.assign(line=lines[found["index"].to_numpy(dtype=int)], procedure=procedure,
                                             trial=trial))
        problems += range_problems(file, forces, lines, layout.keyed, limits)
    failures = [f for f in failures if len(f)]
    problems += _row_problems(file, layout, pd.concat(failures, ignore_index=True) if failures
                              else pd.DataFrame())
    keys = pd.DataFrame(columns=_KEY_COLUMNS)
    if layout.keyed:
        keys = pd.concat(summaries).groupby(["procedure", "trial"], sort=False).agg(
            first=("first", "min"), last=("last", "max"), count=("count", "sum")).reset_index()
        forces["procedure"] = forces["procedure"].astype(object)  # in place: the other columns are not copied
    return _Table(keys, forces, problems, len(lines))


def _check_table(data: TableData | Path, file: str, layout: _Layout, limits: Limits) -> _Table:
    """Every problem of one table that it shows on its own, and its rows that pass. A table without uniqueness
    rules (forces) is read a piece at a time."""
    try:
        if isinstance(data, pd.DataFrame):
            return _check_pieces(iter([frame_text(data, file, layout.columns)]), file, layout, limits)
        size = CHUNK_BYTES if layout.schema.unique is None else None
        try:
            return _check_pieces(text_pieces(data, file, layout.columns, size), file, layout, limits,
                                 lambda: _record_bound(data))
        except WholeText:
            return _check_pieces(text_pieces(data, file, layout.columns, None), file, layout, limits)
    except Unreadable as err:
        return _Table(None, None, err.problems)
    except NotRegularFile as err:  # swapped for a link or a FIFO after _check_file looked
        return _Table(None, None, [_not_regular(file, err.kind, layout)])


def _forces_layout(data: TableData, layout: str) -> _Layout:
    """The layout ``layout`` names; for ``either``: a recording when the header names neither procedure nor trial."""
    if layout != "either":
        try:
            return FORCES_LAYOUTS[layout]
        except KeyError:
            raise ValueError(f"layout must be one of {', '.join(FORCES_LAYOUTS)} or either, got {layout!r}") from None
    if isinstance(data, pd.DataFrame):
        header = [str(c) for c in data.columns]
    else:
        text = data.decode("utf-8-sig", errors="replace") if isinstance(data, bytes) else data
        try:
            header = next(csv.reader(io.StringIO(text.removeprefix("\ufeff"))), [])
        except csv.Error:  # not CSV at all: read as a raw forces.csv, whose checks say what is wrong
            header = []
    recording = header and "procedure" not in header and "trial" not in header
    return FORCES_LAYOUTS["recording" if recording else "forces"]


def read_forces(data: TableData, *, source: str | os.PathLike, layout: str = "forces",
                duration: float | None = None, max_force: float | None = None) -> tuple[pd.DataFrame, list[Problem]]:
    """The rows of one forces table that pass the cell checks (typed: ``t, fx, fy, fz`` float64, ``trial`` int64)
    and every problem of the table in file order, each naming ``source``, its row and what was expected.

    ``data``: the table's CSV text, or its bytes as read from a file (checked to be UTF-8 text too), or a data
    frame (its rows numbered as in the CSV it would be written as: header = row 1). ``layout``: ``forces``, a raw
    ``forces.csv`` (docs/method.md §2: ``procedure,trial,t,fx,fy,fz``, time increasing within each trial); ``recording``,
    the samples of one recording (``t,fx,fy,fz``, time increasing); ``either``, a recording when the header names
    neither ``procedure`` nor ``trial``, else ``forces``. Rules that need ``trials.csv`` (every trial listed there)
    are the folder validator's (:func:`validate_participant`). ``duration`` (T, ``preprocess.duration``) and
    ``max_force`` (``data.max_force_newtons``) bound what is plausible, see :func:`limits` (default: the project's
    params).
    """
    chosen = _forces_layout(data, layout)
    table = _check_table(data, str(source), chosen, limits(duration, max_force))
    coerced = table.coerced if table.coerced is not None else chosen.schema.validate(
        pd.DataFrame({c: pd.Series(dtype=str) for c in chosen.columns}))
    return coerced.reset_index(drop=True), sorted(table.problems, key=lambda p: p.row or 0)


def validate_forces(data: TableData, *, source: str | os.PathLike, layout: str = "forces",
                    duration: float | None = None, max_force: float | None = None) -> list[Problem]:
    """Every problem of one forces table (empty list when it meets the contract); see :func:`read_forces`."""
    return read_forces(data, source=source, layout=layout, duration=duration, max_force=max_force)[1]


# ---------------------------------------------------------------------------------------- one participant folder


@dataclass
class CheckedParticipant:
    """One participant folder after validation: every problem, and the rows of each file that passed."""

    participant: str
    problems: list[Problem]
    trials: pd.DataFrame | None  # coerced rows of trials.csv that passed the cell checks
    forces: pd.DataFrame | None


def _check_file(path: Path, layout: _Layout, bounds: Limits) -> _Table:
    """The checks of one file of a participant folder; a file that is not a regular one (a symbolic link, a FIFO,
    a device) is refused by what it is, before anything opens it."""
    kind = special_kind(path)
    if kind is not None:
        return _Table(None, None, [_not_regular(str(path), kind, layout)])
    if not path.is_file():
        return _Table(None, None, [Problem(str(path), None, None, f"missing file: expected {path.name} with "
                                                                  f"columns {','.join(layout.columns)}")])
    return _check_table(path, str(path), layout, bounds)


def _not_regular(file: str, kind: str, layout: _Layout) -> Problem:
    return Problem(file, None, None, f"{kind}: expected a regular file of CSV text with columns "
                                     f"{','.join(layout.columns)}; it was not read")


def special_file_problems(folder: str | Path) -> list[Problem]:
    """One problem per file of a participant folder (``trials.csv``, ``forces.csv``) that exists but is not a
    regular file, by name and without opening it: what a copy of the folder must refuse before it reads."""
    folder = Path(folder)
    layouts = ((TRIALS, _TRIALS_LAYOUT), (FORCES, FORCES_LAYOUTS["forces"]))
    return [_not_regular(str(folder / name), kind, layout) for name, layout in layouts
            if (kind := special_kind(folder / name)) is not None]


def check_participant(folder: str | Path, *, duration: float | None = None,
                      max_force: float | None = None) -> CheckedParticipant:
    """Validate one participant folder: each file on its own, then the rules across the two files. ``duration``
    and ``max_force``: the plausibility bounds of :func:`limits` (default: the project's params)."""
    folder = Path(folder)
    participant = folder.name
    if not folder.is_dir():
        return CheckedParticipant(participant, [Problem(str(folder), None, None, "not a folder: expected a "
                                  f"participant folder holding {TRIALS} and {FORCES}", participant)], None, None)
    if not any(folder.iterdir()):
        return CheckedParticipant(participant, [Problem(str(folder), None, None, f"empty folder: expected {TRIALS} "
                                  f"and {FORCES}", participant)], None, None)
    bounds = limits(duration, max_force)
    trials = _check_file(folder / TRIALS, _TRIALS_LAYOUT, bounds)
    forces = _check_file(folder / FORCES, FORCES_LAYOUTS["forces"], bounds)
    problems = trials.problems + forces.problems
    if trials.keys is not None and trials.records == 0:
        problems.append(Problem(str(folder / TRIALS), None, None, "no trials: expected at least one data row"))
    if trials.keys is not None and forces.keys is not None:
        problems += _cross_file_problems(folder, trials.keys, forces.keys)
    problems.sort(key=lambda p: (Path(p.file).name != TRIALS, p.file, p.row or 0))
    problems = [replace(p, participant=participant) for p in problems]
    return CheckedParticipant(participant, problems, trials.coerced, forces.coerced)


def _cross_file_problems(folder: Path, trials: pd.DataFrame, forces: pd.DataFrame) -> list[Problem]:
    """Trials listed without samples, and samples of trials that ``trials.csv`` does not list (from the two
    tables' keys)."""
    trial_keys = pd.MultiIndex.from_frame(trials[["procedure", "trial"]])
    sample_keys = pd.MultiIndex.from_frame(forces[["procedure", "trial"]])
    problems = [Problem(str(folder / TRIALS), int(row.first), None,
                        f"no samples: expected rows of {row.procedure} trial {row.trial} in {FORCES}, found none",
                        procedure=row.procedure, trial=int(row.trial))
                for row in trials[~trial_keys.isin(sample_keys)].itertuples(index=False)]
    problems += [Problem(str(folder / FORCES), int(row.first), "trial",
                         f"samples without a trial: {row.count} row(s) of {row.procedure} trial {row.trial} (lines "
                         f"{row.first}-{row.last}), expected a row for it in {TRIALS}",
                         procedure=row.procedure, trial=int(row.trial))
                 for row in forces[~sample_keys.isin(trial_keys)].itertuples(index=False)]
    return problems


def validate_participant(folder: str | Path, *, duration: float | None = None,
                         max_force: float | None = None) -> list[Problem]:
    """Every problem of one participant folder (empty list when it meets the contract); see
    :func:`check_participant`."""
    return check_participant(folder, duration=duration, max_force=max_force).problems

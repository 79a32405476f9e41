"""Read and validate raw CSV tables (SPEC §2): one participant folder's ``trials.csv`` and ``forces.csv``, or one
forces table on its own.

Where it sits: the first step of ``raw -> ingest -> normalize -> ...``. ``data/raw/<participant>/*.csv`` are checked
here and :mod:`forcelang.rawdata.loading` assembles the trials that pass into ``data/interim/trials.parquet``;
``forcelang describe`` checks a user's recording with :func:`read_forces`, the same forces-table validator.

Tables are read as text and checked in one pass: the file itself (text, CSV, header), every cell against
``forcelang.schemas`` (pandera, ``lazy=True``), then the rules that span rows and files (time strictly increasing
within a trial, trials without samples, samples without a trial). Every finding is a :class:`Problem` naming the
file, the 1-based line (the header is line 1), the column and what was expected; files are only ever read.
"""

from __future__ import annotations

import csv
import difflib
import io
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pandera.pandas as pa
import pyarrow as pa_arrow
import pyarrow.compute as pc

from forcelang.schemas import FORCES_COLUMNS, SAMPLE_COLUMNS, SCHEMAS, TRIALS_COLUMNS, VOCABULARY
from forcelang.vocab import compound_direction

TRIALS, FORCES = "trials.csv", "forces.csv"
_MORE_ROWS_SHOWN = 5


@dataclass(frozen=True)
class Problem:
    """One finding in the raw data; ``row`` is the file's 1-based line number (header = 1), None for the file."""

    file: str
    row: int | None
    column: str | None
    message: str
    participant: str | None = None
    procedure: str | None = None
    trial: int | None = None

    def __str__(self) -> str:
        where = [self.file]
        if self.row is not None:
            where.append(f"row {self.row}")
        if self.column is not None:
            where.append(f"column {self.column}")
        return f"{', '.join(where)}: {self.message}"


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
#: ``forces``: a raw ``forces.csv`` (SPEC §2); ``recording``: the samples of one recording, ``t,fx,fy,fz``.
FORCES_LAYOUTS: dict[str, _Layout] = {
    "forces": _Layout(FORCES_COLUMNS, _FORCES_SCHEMA),
    "recording": _Layout(SAMPLE_COLUMNS, _FORCES_SCHEMA.remove_columns(["procedure", "trial"])),
}

TableData = str | bytes | pd.DataFrame


# ---------------------------------------------------------------------------------------------- reading one table


@dataclass
class _Text:
    """The well-formed records of one table: string cells and the line each record starts on."""

    cells: pd.DataFrame
    lines: np.ndarray
    trials: pd.Series  # each record's trial id when it reads as an integer, else <NA>: ties problems to trials


def _found(value: object) -> str:
    return "an empty cell" if value == "" else repr(str(value))


def _suggest(column: str, value: str) -> str:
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


def _decode(data: bytes, file: str) -> tuple[str | None, Problem | None]:
    """The text of ``data``, or the problem that stops it being read as CSV (binary, not UTF-8)."""
    if b"\0" in data:
        kind = "a zip/Excel file" if data.startswith(b"PK\x03\x04") else "binary data"
        line = data[: data.index(b"\0")].count(b"\n") + 1
        return None, Problem(file, line, None, f"not a CSV text file: expected comma-separated text, found {kind} "
                                               "(NUL byte); export the sheet as CSV")
    try:
        return data.decode("utf-8-sig"), None
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        return None, Problem(file, line, None, f"not a UTF-8 text file: expected CSV text, found byte "
                                               f"0x{data[err.start]:02x} that is not UTF-8")


def _header_problems(file: str, header: list[str], expected: tuple[str, ...]) -> list[Problem]:
    problems = []
    seen: set[str] = set()
    for name in header:
        if name in seen:
            problems.append(Problem(file, 1, name, f"duplicate column {name!r}: expected each of "
                                                   f"{','.join(expected)} once"))
        seen.add(name)
    missing = [c for c in expected if c not in seen]
    for name in (h for h in dict.fromkeys(header) if h not in expected):
        close = difflib.get_close_matches(name.strip().lower(), missing, n=1, cutoff=0.5)
        if close:
            missing.remove(close[0])
            message = f"unexpected column {name!r}: did you mean {close[0]!r}?"
        else:
            message = f"unexpected column {name!r}: expected only {','.join(expected)}"
        problems.append(Problem(file, 1, name, message))
    problems += [Problem(file, 1, name, f"missing column {name!r}: expected columns {','.join(expected)}, found "
                                        f"{','.join(header)}") for name in missing]
    return problems


def _records(text: str, header: list[str]) -> tuple[pd.DataFrame, np.ndarray, list[tuple[int, list[str]]]]:
    """The data records of ``text`` with as many fields as ``header``: (string cells, line each starts on), and
    the others as (line, fields). Blank lines are skipped.

    Files without quotes or stray carriage returns (the common, large case) are split by line and counted without
    a Python loop; others go through the csv module, which knows about quoted commas and line breaks.
    """
    n = len(header)
    unix = text.replace("\r\n", "\n")
    if '"' not in unix and "\r" not in unix:
        lines = unix.split("\n")[1:]
        if lines and lines[-1] == "":
            lines.pop()
        array = pa_arrow.array(lines, type=pa_arrow.string())
        fields = pc.count_substring(array, ",").to_numpy(zero_copy_only=False) + 1
        fields[pc.utf8_length(array).to_numpy(zero_copy_only=False) == 0] = 0
        numbers = np.arange(2, len(lines) + 2)
        good = fields == n
        kept = np.asarray(lines, dtype=object)[good]
        cells = (pd.read_csv(io.StringIO("\n".join(kept)), header=None, names=header, dtype=str,
                             keep_default_na=False, quoting=csv.QUOTE_NONE) if len(kept)
                 else pd.DataFrame(columns=header, dtype=str))
        bad = [(int(numbers[i]), lines[i].split(",")) for i in np.flatnonzero(~good & (fields > 0))]
        return cells, numbers[good], bad
    reader = csv.reader(io.StringIO(text, newline=""))
    next(reader)
    rows, numbers, start = [], [], reader.line_num + 1
    for row in reader:
        rows.append(row)
        numbers.append(start)
        start = reader.line_num + 1
    good = np.array([len(r) == n for r in rows], dtype=bool)
    cells = pd.DataFrame([r for r, ok in zip(rows, good) if ok], columns=header, dtype=str)
    bad = [(numbers[i], rows[i]) for i in np.flatnonzero(~good) if rows[i]]
    return cells, np.array(numbers, dtype=int)[good], bad


def _frame_text(frame: pd.DataFrame, file: str, layout: _Layout, problems: list[Problem]) -> _Text | None:
    """An in-memory table read as the CSV it would be written as: its cells as text, row i on line i + 2."""
    header = [str(c) for c in frame.columns]
    header_problems = _header_problems(file, header, layout.columns)
    if header_problems:
        problems += header_problems
        return None
    cells = frame.set_axis(header, axis=1)[list(layout.columns)].reset_index(drop=True)
    cells = cells.astype(object).where(cells.notna(), "").astype(str)
    return _Text(cells=cells, lines=np.arange(2, len(cells) + 2), trials=_trial_ids(cells))


def _read_text(data: TableData, file: str, layout: _Layout, problems: list[Problem]) -> _Text | None:
    """Records of ``data`` with the expected number of fields; every other finding is appended to ``problems``."""
    if isinstance(data, pd.DataFrame):
        return _frame_text(data, file, layout, problems)
    text, problem = _decode(data, file) if isinstance(data, bytes) else (data.removeprefix("\ufeff"), None)
    if text is not None and not text.strip():
        problem = Problem(file, None, None, f"empty file: expected a header line {','.join(layout.columns)} and "
                                            "data rows")
    if problem is not None:
        problems.append(problem)
        return None
    try:
        header = next(csv.reader(io.StringIO(text, newline="")))
        header_problems = _header_problems(file, header, layout.columns)
        if header_problems:
            problems += header_problems
            return None
        cells, lines, bad = _records(text, header)
    except csv.Error as err:
        problems.append(Problem(file, None, None, f"not a readable CSV file: {err}"))
        return None
    for line, fields in bad:
        unclosed = any("\n" in f or "\r" in f for f in fields)
        key = dict(zip(header, fields)) if layout.keyed else {}
        problems.append(Problem(
            file, line, None, f"expected {len(header)} comma-separated fields ({','.join(header)}), "
                              f"found {len(fields)}" + ("; a quote (\") opened on this row is never closed, so "
                                                        "the lines after it were read as one field" if unclosed
                                                        else ""),
            procedure=key.get("procedure") or None,
            trial=_as_trial(key["trial"]) if "trial" in key else None,
        ))
    cells = cells[list(layout.columns)].reset_index(drop=True)
    return _Text(cells=cells, lines=lines, trials=_trial_ids(cells))


def _as_trial(value: str) -> int | None:
    try:
        number = float(value)
    except ValueError:
        return None
    return int(number) if number.is_integer() else None


def _trial_ids(cells: pd.DataFrame) -> pd.Series:
    """Each row's trial id when it reads as an integer (so problems can be tied to a trial), else <NA>."""
    if "trial" not in cells:
        return pd.Series(pd.NA, index=cells.index, dtype="Int64")
    number = pd.to_numeric(cells["trial"], errors="coerce")
    return number.where(np.floor(number) == number).astype("Int64")


# ------------------------------------------------------------------------------------------ cell and row checks


# A failure is (record index, column, kind, found value, message); cell failures get their message only when
# reported, because one problem is reported per (column, kind, trial) however many rows fail.
_FAILURE_COLUMNS = ["index", "column", "kind", "found", "message"]


def _cell_failures(layout: _Layout, text: _Text) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """Failing cells of one table, one per cell, from pandera's failure cases; and the coerced table when no cell
    fails."""
    cells = text.cells
    try:
        return pd.DataFrame(columns=_FAILURE_COLUMNS), layout.schema.validate(cells, lazy=True)
    except pa.errors.SchemaErrors as err:
        cases = err.failure_cases
    check = cases["check"].astype(str)
    cases = cases.assign(kind=np.where(check.str.startswith("coerce_dtype"), "coerce", check))
    cases = cases[cases["index"].notna() & ~check.str.startswith("dtype(")].astype({"index": int})
    uniqueness = cases["kind"] == "multiple_fields_uniqueness"
    # A cell that failed coercion also fails the checks after it: report it once, as the coercion failure.
    per_cell = (cases[~uniqueness].sort_values("kind", key=lambda k: k != "coerce", kind="stable")
                .drop_duplicates(["index", "column"]))
    failures = per_cell.assign(found=per_cell["failure_case"].astype(str), message=None)[_FAILURE_COLUMNS]
    duplicated = np.sort(cases.loc[uniqueness, "index"].unique())
    if len(duplicated):
        trial = text.trials.astype(str).where(text.trials.notna(), cells["trial"])
        keys = (cells["procedure"].astype(str) + " trial " + trial).loc[duplicated]
        first_index = keys.groupby(keys).transform(lambda s: s.index[0])
        later = [(index, "trial", "duplicate", key, f"duplicate trial id: {key} is also on row "
                  f"{text.lines[first_index[index]]}; expected each trial id once per procedure")
                 for index, key in keys.items() if index != first_index[index]]
        failures = pd.concat([failures, pd.DataFrame(later, columns=_FAILURE_COLUMNS)], ignore_index=True)
    return failures, None


def _time_failures(text: _Text, forces: pd.DataFrame) -> pd.DataFrame:
    """Samples whose time is not after the previous sample of the same trial (of the recording), in file order.

    ``forces`` holds the coerced rows that passed the cell checks, indexed by record.
    """
    keys = ["procedure", "trial"] if "trial" in forces else []

    def previous_of(series: pd.Series) -> pd.Series:
        return series.groupby([forces[k] for k in keys], sort=False).shift() if keys else series.shift()

    previous = previous_of(forces["t"])
    previous_index = previous_of(pd.Series(forces.index, index=forces.index))
    bad = forces[(previous >= forces["t"]).to_numpy()]
    first = set(bad.drop_duplicates(keys).index if keys else bad.index[:1])
    return pd.DataFrame([
        (i, "t", "order", row.t,
         f"time not strictly increasing{f' within {row.procedure} trial {row.trial}' if keys else ''}: expected "
         f"t > {float(previous.at[i])!r} (row {text.lines[int(previous_index.at[i])]}), found {float(row.t)!r}"
         if i in first else None)
        for i, row in zip(bad.index, bad.itertuples(index=False))
    ], columns=_FAILURE_COLUMNS)


def _cell_message(layout: _Layout, column: str, kind: str, found: str) -> str:
    message = f"expected {layout.schema.columns[column].description}, found {_found(found)}"
    return message + (_suggest(column, found) if kind.startswith("isin") else "")


def _row_problems(file: str, layout: _Layout, text: _Text, failures: pd.DataFrame) -> list[Problem]:
    """One problem per (column, kind, trial): the first failing row, with the other rows listed after it."""
    if failures.empty:
        return []
    index = failures["index"].to_numpy(dtype=int)
    procedure = text.cells["procedure"].to_numpy()[index] if layout.keyed else ""
    failures = failures.assign(
        line=text.lines[index], procedure=procedure, trial=text.trials.to_numpy()[index],
    ).sort_values("line", kind="stable")
    problems = []
    for _, group in failures.groupby(["column", "kind", "procedure", "trial"], sort=False, dropna=False):
        first = group.iloc[0]
        message = first["message"] or _cell_message(layout, first["column"], first["kind"], first["found"])
        if len(group) > 1:
            more = ", ".join(str(n) for n in group["line"].iloc[1:1 + _MORE_ROWS_SHOWN])
            more += ", ..." if len(group) > 1 + _MORE_ROWS_SHOWN else ""
            message += f" (also rows {more}: {len(group)} rows in all)"
        trial = first["trial"]
        problems.append(Problem(
            file, int(first["line"]), str(first["column"]), message,
            procedure=str(first["procedure"]) or None, trial=None if pd.isna(trial) else int(trial),
        ))
    return problems


@dataclass
class _Table:
    text: _Text | None  # None when the table could not be read (problems say why)
    coerced: pd.DataFrame | None  # rows that passed the cell checks, typed by the schema
    problems: list[Problem]


def _check_table(data: TableData, file: str, layout: _Layout) -> _Table:
    """Every problem of one table that it shows on its own, and its rows that pass."""
    problems: list[Problem] = []
    text = _read_text(data, file, layout, problems)
    if text is None:
        return _Table(None, None, problems)
    failures, coerced = _cell_failures(layout, text)
    if coerced is None:
        # The rows left once the failing ones are gone pass the schema; validating them gives them its types.
        coerced = layout.schema.validate(text.cells.drop(index=failures["index"].unique()))
    if "t" in layout.columns:
        failures = pd.concat([failures, _time_failures(text, coerced)], ignore_index=True)
    return _Table(text, coerced, problems + _row_problems(file, layout, text, failures))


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


def read_forces(data: TableData, *, source: str | os.PathLike,
                layout: str = "forces") -> tuple[pd.DataFrame, list[Problem]]:
    """The rows of one forces table that pass the cell checks (typed: ``t, fx, fy, fz`` float64, ``trial`` int64)
    and every problem of the table in file order, each naming ``source``, its row and what was expected.

    ``data``: the table's CSV text, or its bytes as read from a file (checked to be UTF-8 text too), or a data
    frame (its rows numbered as in the CSV it would be written as: header = row 1). ``layout``: ``forces``, a raw
    ``forces.csv`` (SPEC §2: ``procedure,trial,t,fx,fy,fz``, time increasing within each trial); ``recording``,
    the samples of one recording (``t,fx,fy,fz``, time increasing); ``either``, a recording when the header names
    neither ``procedure`` nor ``trial``, else ``forces``. Rules that need ``trials.csv`` (every trial listed there)
    are the folder validator's (:func:`validate_participant`).
    """
    chosen = _forces_layout(data, layout)
    table = _check_table(data, str(source), chosen)
    coerced = table.coerced if table.coerced is not None else chosen.schema.validate(
        pd.DataFrame({c: pd.Series(dtype=str) for c in chosen.columns}))
    return coerced.reset_index(drop=True), sorted(table.problems, key=lambda p: p.row or 0)


def validate_forces(data: TableData, *, source: str | os.PathLike, layout: str = "forces") -> list[Problem]:
    """Every problem of one forces table (empty list when it meets the contract); see :func:`read_forces`."""
    return read_forces(data, source=source, layout=layout)[1]


# ---------------------------------------------------------------------------------------- one participant folder


@dataclass
class CheckedParticipant:
    """One participant folder after validation: every problem, and the rows of each file that passed."""

    participant: str
    problems: list[Problem]
    trials: pd.DataFrame | None  # coerced rows of trials.csv that passed the cell checks
    forces: pd.DataFrame | None


def _check_file(path: Path, layout: _Layout) -> _Table:
    if not path.is_file():
        return _Table(None, None, [Problem(str(path), None, None, f"missing file: expected {path.name} with "
                                                                  f"columns {','.join(layout.columns)}")])
    return _check_table(path.read_bytes(), str(path), layout)


def check_participant(folder: str | Path) -> CheckedParticipant:
    """Validate one participant folder: each file on its own, then the rules across the two files."""
    folder = Path(folder)
    participant = folder.name
    if not folder.is_dir():
        return CheckedParticipant(participant, [Problem(str(folder), None, None, "not a folder: expected a "
                                  f"participant folder holding {TRIALS} and {FORCES}", participant)], None, None)
    if not any(folder.iterdir()):
        return CheckedParticipant(participant, [Problem(str(folder), None, None, f"empty folder: expected {TRIALS} "
                                  f"and {FORCES}", participant)], None, None)
    trials = _check_file(folder / TRIALS, _TRIALS_LAYOUT)
    forces = _check_file(folder / FORCES, FORCES_LAYOUTS["forces"])
    problems = trials.problems + forces.problems
    if trials.text is not None and trials.text.cells.empty:
        problems.append(Problem(str(folder / TRIALS), None, None, "no trials: expected at least one data row"))
    if trials.text is not None and forces.text is not None:
        problems += _cross_file_problems(folder, trials.text, forces.text)
    problems.sort(key=lambda p: (Path(p.file).name != TRIALS, p.file, p.row or 0))
    problems = [replace(p, participant=participant) for p in problems]
    return CheckedParticipant(participant, problems, trials.coerced, forces.coerced)


def _cross_file_problems(folder: Path, trials: _Text, forces: _Text) -> list[Problem]:
    """Trials listed without samples, and samples of trials that ``trials.csv`` does not list."""
    trial_keys = pd.MultiIndex.from_arrays([trials.cells["procedure"], trials.trials])
    sample_keys = pd.MultiIndex.from_arrays([forces.cells["procedure"], forces.trials])
    problems = []
    for i in np.flatnonzero(~trial_keys.isin(sample_keys) & trials.trials.notna().to_numpy()):
        procedure, trial = trial_keys[i]
        problems.append(Problem(str(folder / TRIALS), int(trials.lines[i]), None,
                                f"no samples: expected rows of {procedure} trial {trial} in {FORCES}, found none",
                                procedure=procedure, trial=int(trial)))
    orphan = ~sample_keys.isin(trial_keys) & forces.trials.notna().to_numpy()
    if orphan.any():
        frame = pd.DataFrame({"procedure": sample_keys.get_level_values(0)[orphan],
                              "trial": sample_keys.get_level_values(1)[orphan], "line": forces.lines[orphan]})
        for (procedure, trial), group in frame.groupby(["procedure", "trial"], sort=False):
            problems.append(Problem(
                str(folder / FORCES), int(group["line"].iloc[0]), "trial",
                f"samples without a trial: {len(group)} row(s) of {procedure} trial {trial} (lines "
                f"{group['line'].iloc[0]}-{group['line'].iloc[-1]}), expected a row for it in {TRIALS}",
                procedure=procedure, trial=int(trial)))
    return problems


def validate_participant(folder: str | Path) -> list[Problem]:
    """Every problem of one participant folder (empty list when it meets the contract)."""
    return check_participant(folder).problems

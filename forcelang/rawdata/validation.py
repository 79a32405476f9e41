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
import functools
import io
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd
import pandera.pandas as pa
import pyarrow as pa_arrow
import pyarrow.compute as pc

from forcelang.io import load_params
from forcelang.schemas import FORCES_COLUMNS, SAMPLE_COLUMNS, SCHEMAS, TRIALS_COLUMNS, VOCABULARY
from forcelang.vocab import FORCE_AXES, compound_direction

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


# ---------------------------------------------------------------------------------------------- plausibility

#: A trial whose samples span more than this many T, or whose median time step is over _MS_STEP seconds, reads as
#: a clock in milliseconds (SPEC §2 asks for seconds; the digitized trials last 0.2-6.8 s with steps of 0.3-11 ms).
_MS_SPAN_FACTOR = 10.0
_MS_STEP = 1.0
#: A trial whose largest |F| over the three axes is under this many newtons recorded no force: it has no
#: participant scale (preprocess.normalize max_abs / rms divide by it).
_NO_FORCE = 1e-6
_SHIPPED_PARAMS = Path(__file__).resolve().parents[2] / "params.yaml"


@dataclass(frozen=True)
class Limits:
    """What a plausible recording stays within beyond its cells: every trial starts before ``duration`` (T,
    ``preprocess.duration``, seconds) and every |fx|, |fy|, |fz| is at most ``max_force`` (``data.max_force_newtons``)."""

    duration: float
    max_force: float

    @classmethod
    def from_params(cls, params: Mapping) -> Limits:
        return cls(float(params["preprocess"]["duration"]), float(params["data"]["max_force_newtons"]))


def limits(duration: float | None = None, max_force: float | None = None) -> Limits:
    """The limits tables are validated against: those given; each one not given from the project's params
    (``params.yaml`` of the working directory, where DVC and the CLI run, when it declares both keys; else the
    ``params.yaml`` shipped beside the package)."""
    if duration is None or max_force is None:
        for path in (Path("params.yaml"), _SHIPPED_PARAMS):
            try:
                project = Limits.from_params(load_params(path))
                break
            except (OSError, KeyError, TypeError, ValueError):
                continue
        else:
            raise ValueError("no preprocess.duration / data.max_force_newtons in params.yaml: pass duration= and "
                             "max_force=")
        duration = project.duration if duration is None else duration
        max_force = project.max_force if max_force is None else max_force
    return Limits(float(duration), float(max_force))


# ---------------------------------------------------------------------------------------------- reading one table

#: forces.csv is read and checked this many bytes (whole lines) at a time, so memory stays a small multiple of the
#: file's typed rows however large it is.
_CHUNK_BYTES = 2 << 20


@dataclass
class _Text:
    """The well-formed records of one table or one piece of it: string cells (indexed by record number in the
    table), the line each record starts on, and the records with the wrong number of fields as (line, fields)."""

    cells: pd.DataFrame
    lines: np.ndarray
    trials: pd.Series  # each record's trial id when it reads as an integer, else <NA>: ties problems to trials
    header: list[str]
    bad: list[tuple[int, list[str]]]

    @property
    def offset(self) -> int:
        return int(self.cells.index[0]) if len(self.cells) else 0


class _Unreadable(Exception):
    """The table cannot be read as CSV; ``problems`` say why (and are its only problems)."""

    def __init__(self, problems: list[Problem]) -> None:
        super().__init__()
        self.problems = problems


class _WholeText(Exception):
    """The table needs reading in one piece (quotes, stray carriage returns, a blank start)."""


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


def _decode(data: bytes, file: str, lines_before: int = 0, first: bool = True) -> str:
    """The text of ``data`` (a piece of a file after ``lines_before`` line breaks); raises :class:`_Unreadable`
    when it cannot be read as CSV (binary, not UTF-8)."""
    if b"\0" in data:
        kind = "a zip/Excel file" if first and data.startswith(b"PK\x03\x04") else "binary data"
        line = lines_before + data[: data.index(b"\0")].count(b"\n") + 1
        raise _Unreadable([Problem(file, line, None, f"not a CSV text file: expected comma-separated text, found "
                                                     f"{kind} (NUL byte); export the sheet as CSV")])
    try:
        return data.decode("utf-8-sig" if first else "utf-8")
    except UnicodeDecodeError as err:
        line = lines_before + data[: err.start].count(b"\n") + 1
        raise _Unreadable([Problem(file, line, None, f"not a UTF-8 text file: expected CSV text, found byte "
                                                     f"0x{data[err.start]:02x} that is not UTF-8")]) from None


def _delimiter_problem(file: str, header: list[str]) -> Problem | None:
    """A header read as one field that another delimiter would split: the file uses ``;``, tab or ``|``."""
    if len(header) != 1:
        return None
    for delimiter, name in ((";", "';'"), ("\t", "tab"), ("|", "'|'")):
        if delimiter in header[0]:
            return Problem(file, 1, None, f"{Path(file).name} uses {name} as delimiter; expected ',' (columns "
                                          f"{header[0].replace(delimiter, ',')}): save it as comma-separated CSV")
    return None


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


def _split_records(lines: list[str], header: list[str], first_line: int) -> tuple[pd.DataFrame, np.ndarray, list]:
    """Unquoted ``lines`` (the first on line ``first_line``) split into records with as many fields as ``header``
    (string cells, line of each) and the others as (line, fields); blank lines are skipped. No Python loop over
    the lines: pyarrow counts the fields, pandas splits them."""
    n = len(header)
    array = pa_arrow.array(lines, type=pa_arrow.string())
    fields = pc.count_substring(array, ",").to_numpy(zero_copy_only=False) + 1
    fields[pc.utf8_length(array).to_numpy(zero_copy_only=False) == 0] = 0
    del array
    numbers = np.arange(first_line, first_line + len(lines))
    good = fields == n
    kept = np.asarray(lines, dtype=object)[good]
    cells = (pd.read_csv(io.StringIO("\n".join(kept)), header=None, names=header, dtype=str,
                         keep_default_na=False, quoting=csv.QUOTE_NONE) if len(kept)
             else pd.DataFrame(columns=header, dtype=str))
    bad = [(int(numbers[i]), lines[i].split(",")) for i in np.flatnonzero(~good & (fields > 0))]
    return cells, numbers[good], bad


def _csv_records(text: str, header: list[str]) -> tuple[pd.DataFrame, np.ndarray, list]:
    """The records of a whole ``text`` through the csv module, which knows quoted commas and line breaks."""
    reader = csv.reader(io.StringIO(text, newline=""))
    next(reader)
    rows, numbers, start = [], [], reader.line_num + 1
    for row in reader:
        rows.append(row)
        numbers.append(start)
        start = reader.line_num + 1
    good = np.array([len(r) == len(header) for r in rows], dtype=bool)
    cells = pd.DataFrame([r for r, ok in zip(rows, good) if ok], columns=header, dtype=str)
    bad = [(numbers[i], rows[i]) for i in np.flatnonzero(~good) if rows[i]]
    return cells, np.array(numbers, dtype=int)[good], bad


def _pieces(data: str | bytes | Path, size: int | None) -> Iterator[str | bytes]:
    """``data`` (text, bytes, or a file read as bytes) in pieces of about ``size`` that end at a line break (the
    last at the end); all of it in one piece when ``size`` is None. At least one piece, maybe empty."""
    if isinstance(data, Path):
        with open(data, "rb") as fh:
            rest = b""
            while block := fh.read(size or -1):
                block, rest = rest + block, b""
                cut = block.rfind(b"\n") + 1 if size else len(block)
                if cut:
                    yield block[:cut]
                rest = block[cut:]
            yield rest
        return
    newline = b"\n" if isinstance(data, bytes) else "\n"
    start = 0
    while size and len(data) - start > size:
        cut = data.find(newline, start + size)
        if cut < 0:
            break
        yield data[start:cut + 1]
        start = cut + 1
    yield data[start:]


def _text_pieces(data: str | bytes | Path, file: str, layout: _Layout, size: int | None) -> Iterator[_Text]:
    """The records of ``data`` piece by piece; raises :class:`_Unreadable` for a file that cannot be read as this
    table, :class:`_WholeText` when it must be read in one piece (``size=None``)."""
    lines_before, records, header = 0, 0, None
    for k, piece in enumerate(_pieces(data, size)):
        if header is not None and not piece:
            continue
        text = piece if isinstance(piece, str) else _decode(piece, file, lines_before, first=k == 0)
        if k == 0:
            text = text.removeprefix("\ufeff")
            if not text.strip():
                if size is not None and len(piece) >= size:
                    raise _WholeText
                raise _Unreadable([Problem(file, None, None, f"empty file: expected a header line "
                                                             f"{','.join(layout.columns)} and data rows")])
            try:
                header = next(csv.reader(io.StringIO(text, newline="")))
            except csv.Error as err:
                raise _Unreadable([Problem(file, None, None, f"not a readable CSV file: {err}")]) from None
            problems = _header_problems(file, header, layout.columns)
            if problems:
                delimiter = _delimiter_problem(file, header)
                raise _Unreadable([delimiter] if delimiter else problems)
        unix = text.replace("\r\n", "\n")
        if '"' in unix or "\r" in unix:
            if size is not None:
                raise _WholeText
            try:
                cells, numbers, bad = _csv_records(text, header)
            except csv.Error as err:
                raise _Unreadable([Problem(file, None, None, f"not a readable CSV file: {err}")]) from None
        else:
            lines = unix.split("\n")
            if lines[-1] == "":
                lines.pop()
            cells, numbers, bad = _split_records(lines[1:] if k == 0 else lines, header, lines_before + 1 + (k == 0))
        del text, unix
        lines_before += piece.count(b"\n" if isinstance(piece, bytes) else "\n")
        cells = cells[list(layout.columns)].set_axis(pd.RangeIndex(records, records + len(cells)))
        records += len(cells)
        yield _Text(cells=cells, lines=numbers, trials=_trial_ids(cells), header=header, bad=bad)


def _frame_text(frame: pd.DataFrame, file: str, layout: _Layout) -> _Text:
    """An in-memory table read as the CSV it would be written as: its cells as text, row i on line i + 2."""
    header = [str(c) for c in frame.columns]
    header_problems = _header_problems(file, header, layout.columns)
    if header_problems:
        raise _Unreadable(header_problems)
    cells = frame.set_axis(header, axis=1)[list(layout.columns)].reset_index(drop=True)
    cells = cells.astype(object).where(cells.notna(), "").astype(str)
    return _Text(cells=cells, lines=np.arange(2, len(cells) + 2), trials=_trial_ids(cells), header=header, bad=[])


def _field_problems(file: str, layout: _Layout, text: _Text) -> list[Problem]:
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
            trial=_as_trial(key["trial"]) if "trial" in key else None,
        ))
    return problems


_MAX_TRIAL = 2**62  # trial ids beyond this are not read as trials (they would not fit the issues table's int64)


def _as_trial(value: str) -> int | None:
    try:
        number = float(value)
    except ValueError:
        return None
    return int(number) if number.is_integer() and abs(number) < _MAX_TRIAL else None


def _trial_ids(cells: pd.DataFrame) -> pd.Series:
    """Each row's trial id when it reads as an integer (so problems can be tied to a trial), else <NA>."""
    if "trial" not in cells:
        return pd.Series(pd.NA, index=cells.index, dtype="Int64")
    number = pd.to_numeric(cells["trial"], errors="coerce")
    return number.where((np.floor(number) == number) & (number.abs() < _MAX_TRIAL)).astype("Int64")


# ------------------------------------------------------------------------------------------ cell and row checks


# A failure is (record index, column, kind, found value, message); cell failures get their message only when
# reported, because one problem is reported per (column, kind, trial) however many rows fail. Located failures add
# the record's line, procedure and trial.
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
                  f"{text.lines[first_index[index] - text.offset]}; expected each trial id once per procedure")
                 for index, key in keys.items() if index != first_index[index]]
        failures = pd.concat([failures, pd.DataFrame(later, columns=_FAILURE_COLUMNS)], ignore_index=True)
    return failures, None


def _locate(failures: pd.DataFrame, lines: np.ndarray, procedure: np.ndarray | str, trial: np.ndarray,
            offset: int = 0) -> pd.DataFrame:
    """``failures`` with each record's line, procedure and trial (arrays by record number - ``offset``)."""
    at = failures["index"].to_numpy(dtype=int) - offset
    return failures.assign(line=lines[at], procedure=procedure[at] if not isinstance(procedure, str) else procedure,
                           trial=trial[at])


def _keys_of(forces: pd.DataFrame, keyed: bool) -> np.ndarray:
    """Each row's trial as one integer (0 for a recording): grouping by it factorizes the keys only once."""
    if not keyed:
        return np.zeros(len(forces), dtype=np.int64)
    code = forces["procedure"].cat.codes.to_numpy().astype(np.int64)  # two procedures: one bit
    return forces["trial"].to_numpy(dtype=np.int64) * 2 + code  # distinct for trial ids under 2**62


#: Trials whose rows are contiguous (the usual file) are checked on their runs of rows, without grouping; up to
#: this many runs (a median each), beyond that as groups.
_MAX_RUNS = 100_000


def _runs(keys: np.ndarray) -> np.ndarray | None:
    """The first position of each trial's rows when every trial's rows are one contiguous run (``keys``: each
    row's trial, :func:`_keys_of`), in file order; None when some trial's rows are split or there are no rows."""
    if not len(keys):
        return None
    starts = np.concatenate([[0], np.flatnonzero(keys[1:] != keys[:-1]) + 1])
    if len(starts) > _MAX_RUNS or len(np.unique(keys[starts])) != len(starts):
        return None
    return starts


def _time_failures(lines: np.ndarray, forces: pd.DataFrame, keyed: bool, keys: np.ndarray,
                   starts: np.ndarray | None = None) -> pd.DataFrame:
    """Samples whose time is not after the previous sample of the same trial (of the recording), in file order.

    ``forces`` holds the coerced rows that passed the cell checks, indexed by record; ``lines[record]`` its line;
    ``keys`` each row's trial (:func:`_keys_of`); ``starts`` the first row of each run when trials are contiguous
    (:func:`_runs`): the previous sample is then the row before, and nothing is grouped.
    """
    t = forces["t"].to_numpy()
    if starts is not None:
        at = np.flatnonzero(t[:-1] >= t[1:]) + 1
        at = at[~np.isin(at, starts)]
        previous, previous_index = t[at - 1], forces.index.to_numpy()[at - 1]
    else:
        def previous_of(series: pd.Series) -> np.ndarray:
            return series.groupby(keys, sort=False, observed=True).shift().to_numpy()

        previous = previous_of(forces["t"])
        at = np.flatnonzero(previous >= t)
        previous = previous[at]
        previous_index = previous_of(pd.Series(forces.index, index=forces.index))[at]
    bad = forces.iloc[at]
    first = set(bad.drop_duplicates(["procedure", "trial"]).index if keyed else bad.index[:1])
    return pd.DataFrame([
        (i, "t", "order", row.t,
         f"time not strictly increasing{f' within {row.procedure} trial {row.trial}' if keyed else ''}: expected "
         f"t > {float(previous[k])!r} (row {lines[int(previous_index[k])]}), found {float(row.t)!r}"
         if i in first else None)
        for k, (i, row) in enumerate(zip(bad.index, bad.itertuples(index=False)))
    ], columns=_FAILURE_COLUMNS)


def _trial_failures(forces: pd.DataFrame, keyed: bool, keys: np.ndarray, limits: Limits,
                    starts: np.ndarray | None = None) -> pd.DataFrame:
    """Trials (or the recording) that resampling cannot use or that are not a recording in seconds and newtons:
    a start at or after T, a clock that reads as milliseconds, no force at all; each at the trial's first row.
    ``starts``: see :func:`_time_failures` (each trial's figures from its run of rows, as the groups give them)."""
    if forces.empty:
        return pd.DataFrame(columns=_FAILURE_COLUMNS)
    t = forces["t"]
    if starts is not None:
        values = t.to_numpy()
        ends = np.append(starts[1:], len(values))
        start = values[starts]
        with np.errstate(over="ignore", invalid="ignore"):
            span = values[ends - 1] - start
            step = np.array([np.median(values[a + 1:b] - values[a:b - 1]) if b - a > 1 else np.nan
                             for a, b in zip(starts.tolist(), ends.tolist())], dtype=np.float64)
        peak = np.abs(forces[FORCE_AXES[0]].to_numpy())
        for axis in FORCE_AXES[1:]:
            np.maximum(peak, np.abs(forces[axis].to_numpy()), out=peak)
        peak = np.maximum.reduceat(peak, starts)
        heads = forces.iloc[starts]
    else:
        grouped = t.groupby(keys, sort=False, observed=True)
        first = (grouped.cumcount() == 0).to_numpy()

        def per_trial(series: pd.Series, how: str) -> np.ndarray:
            return series.groupby(keys, sort=False, observed=True).transform(how).to_numpy()[first]

        start = t.to_numpy()[first]
        with np.errstate(over="ignore", invalid="ignore"):
            span = per_trial(t, "last") - start
        step = per_trial(grouped.diff(), "median")
        peak = per_trial(pd.Series(np.maximum.reduce([np.abs(forces[a].to_numpy()) for a in FORCE_AXES]),
                                   index=forces.index), "max")
        heads = forces[first]
    rows = []
    for i, (index, head) in enumerate(zip(heads.index, heads.itertuples(index=False))):
        within = f" in {head.procedure} trial {head.trial}" if keyed else ""
        if not start[i] < limits.duration:
            rows.append((index, "t", "start", start[i], f"trial starts at or after T{within}: first sample at "
                         f"t = {float(start[i])!r} s, expected t < T = {limits.duration:g} s (preprocess.duration): "
                         "resampling keeps [t0, T], which holds nothing"))
        if span[i] > _MS_SPAN_FACTOR * limits.duration or step[i] > _MS_STEP:
            rows.append((index, "t", "unit", start[i], f"time looks like milliseconds, not seconds{within}: the "
                         f"samples span {span[i]:g} with a median step of {step[i]:g}; expected t in seconds "
                         f"(SPEC §2): a trial under {_MS_SPAN_FACTOR:g} T = {_MS_SPAN_FACTOR * limits.duration:g} "
                         f"s long with a median step under {_MS_STEP:g} s"))
        if keyed and not peak[i] >= _NO_FORCE:
            rows.append((index, None, "no_force", peak[i], f"no force recorded{within}: every |fx|, |fy|, |fz| "
                         f"is under {_NO_FORCE:g} N (largest {peak[i]:g} N); expected a push: a trial without "
                         "force has no scale for preprocess.normalize"))
    return pd.DataFrame(rows, columns=_FAILURE_COLUMNS)


def _also(lines: Sequence[int], total: int) -> str:
    """`` (also rows 7, 9, ...: 12 rows in all)`` after the message of the first of ``total`` failing rows."""
    if total <= 1:
        return ""
    more = ", ".join(str(n) for n in lines[1:1 + _MORE_ROWS_SHOWN]) + (", ..." if total > 1 + _MORE_ROWS_SHOWN
                                                                      else "")
    return f" (also rows {more}: {total} rows in all)"


def _range_problems(file: str, forces: pd.DataFrame, lines: np.ndarray, keyed: bool,
                    limits: Limits) -> list[Problem]:
    """Forces beyond ``limits.max_force``: one problem per (axis, trial), its first row, the others listed after.
    Grouped on arrays, not rows, since a file in another unit has every sample out of range."""
    problems = []
    for axis in FORCE_AXES:
        values = forces[axis].to_numpy()
        with np.errstate(invalid="ignore"):
            at = np.flatnonzero(~(np.abs(values) <= limits.max_force))
        if not at.size:
            continue
        frame = pd.DataFrame({"at": at, "trial": forces["trial"].to_numpy()[at] if keyed else 0,
                              "procedure": forces["procedure"].to_numpy()[at] if keyed else ""})
        for (procedure, trial), group in frame.groupby(["procedure", "trial"], sort=False):
            rows = lines[forces.index.to_numpy()[group["at"].to_numpy()[:1 + _MORE_ROWS_SHOWN]]]
            found = float(values[group["at"].iloc[0]])
            problems.append(Problem(
                file, int(rows[0]), axis, f"implausible force: expected |{axis}| <= {limits.max_force:g} N "
                f"(data.max_force_newtons), found {found!r}; forces are in newtons (SPEC §2)" + _also(rows, len(group)),
                procedure=str(procedure) if keyed else None, trial=int(trial) if keyed else None))
    return problems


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
            message + _also(group["line"].tolist(), len(group)),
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


def _keys(text: _Text) -> pd.DataFrame:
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
        with open(data, "rb") as fh:
            while block := fh.read(4 * _CHUNK_BYTES):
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


def _check_pieces(pieces: Iterator[_Text], file: str, layout: _Layout, limits: Limits,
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
        keys = _keys_of(forces, layout.keyed)
        starts = _runs(keys)
        for found in (_time_failures(lines, forces, layout.keyed, keys, starts),
                      _trial_failures(forces, layout.keyed, keys, limits, starts)):
            if len(found):
                typed = forces.loc[found["index"]]
                procedure = typed["procedure"].to_numpy() if layout.keyed else ""
                trial = typed["trial"].to_numpy() if layout.keyed else np.full(len(found), None)
                failures.append(found.assign(line=lines[found["index"].to_numpy(dtype=int)], procedure=procedure,
                                             trial=trial))
        problems += _range_problems(file, forces, lines, layout.keyed, limits)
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
            return _check_pieces(iter([_frame_text(data, file, layout)]), file, layout, limits)
        size = _CHUNK_BYTES if layout.schema.unique is None else None
        try:
            return _check_pieces(_text_pieces(data, file, layout, size), file, layout, limits,
                                 lambda: _record_bound(data))
        except _WholeText:
            return _check_pieces(_text_pieces(data, file, layout, None), file, layout, limits)
    except _Unreadable as err:
        return _Table(None, None, err.problems)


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
    ``forces.csv`` (SPEC §2: ``procedure,trial,t,fx,fy,fz``, time increasing within each trial); ``recording``,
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
    if not path.is_file():
        return _Table(None, None, [Problem(str(path), None, None, f"missing file: expected {path.name} with "
                                                                  f"columns {','.join(layout.columns)}")])
    return _check_table(path, str(path), layout, bounds)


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

"""Read and validate raw participant folders (SPEC §2) and assemble the trials table that ``ingest`` writes.

Data flow: ``data/raw/<participant>/{trials,forces}.csv`` -> :func:`load_raw` -> ``data/interim/trials.parquet``.
Files are read as text and checked in one pass: the file itself (present, text, CSV, header), every cell against
``forcelang.schemas`` (pandera, ``lazy=True``), then the rules that span rows and files (time strictly increasing
within a trial, trials without samples, samples without a trial). Every finding is a :class:`Problem` naming the
file, the 1-based line (the header is line 1), the column and what was expected; raw files are only ever read.

Also here: :func:`import_pickles` (the authors' per-trial pickle release -> the raw layout, through a restricted
unpickler), :func:`data_fingerprint` (tracking) and :func:`participant_trial_hashes` (duplicate detection).
"""

from __future__ import annotations

import builtins
import codecs
import csv
import difflib
import hashlib
import io
import pickle
import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pandera.pandas as pa
import pyarrow as pa_arrow
import pyarrow.compute as pc
from numpy._core import multiarray, numeric  # numpy >= 2 (pyproject); older pickles say numpy.core

from forcelang.io import write_csv
from forcelang.schemas import COLUMNS, FORCES_COLUMNS, SCHEMAS, TRIALS_COLUMNS, VOCABULARY
from forcelang.vocab import compound_direction

TRIALS, FORCES = "trials.csv", "forces.csv"
TABLE_COLUMNS: tuple[str, ...] = (
    "participant", "procedure", "trial", "phrase", "modifier", "direction", "t", "fx", "fy", "fz",
)
ISSUE_COLUMNS: tuple[str, ...] = ("participant", "procedure", "trial", "file", "row", "column", "problem")
SAMPLE_COLUMNS: tuple[str, ...] = ("t", "fx", "fy", "fz")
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


class RawDataError(Exception):
    """Raw data that does not meet the contract; ``problems`` holds every finding of the pass."""

    def __init__(self, problems: list[Problem], *, summary: str = "problem(s) in the raw data") -> None:
        self.problems = list(problems)
        lines = [f"{len(self.problems)} {summary}:"] + [str(p) for p in self.problems]
        super().__init__("\n".join(lines))


def issues_frame(problems: list[Problem]) -> pd.DataFrame:
    """The ``reports/ingest_issues.csv`` table: one row per problem, columns :data:`ISSUE_COLUMNS`."""
    frame = pd.DataFrame(
        [(p.participant, p.procedure, p.trial, p.file, p.row, p.column, p.message) for p in problems],
        columns=list(ISSUE_COLUMNS),
    )
    return frame.astype({"trial": "Int64", "row": "Int64"})


# ---------------------------------------------------------------------------------------------- reading one file


@dataclass
class _Text:
    """The well-formed records of one CSV file: string cells and the line each record starts on."""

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


def _file_problem(path: Path, message: str, row: int | None = None, column: str | None = None) -> Problem:
    return Problem(str(path), row, column, message, participant=path.parent.name)


def _decode(path: Path) -> tuple[str | None, Problem | None]:
    """The file's text, or the problem that stops it being read as CSV (missing, empty, binary, not UTF-8)."""
    if not path.is_file():
        return None, _file_problem(path, f"missing file: expected {path.name} with columns "
                                         f"{','.join(COLUMNS[path.name])}")
    data = path.read_bytes()
    if not data.strip():
        return None, _file_problem(path, f"empty file: expected a header line {','.join(COLUMNS[path.name])} "
                                         "and data rows")
    if b"\0" in data:
        kind = "a zip/Excel file" if data.startswith(b"PK\x03\x04") else "binary data"
        line = data[: data.index(b"\0")].count(b"\n") + 1
        return None, _file_problem(path, f"not a CSV text file: expected comma-separated text, found {kind} "
                                         "(NUL byte); export the sheet as CSV", row=line)
    try:
        return data.decode("utf-8-sig"), None
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        return None, _file_problem(path, f"not a UTF-8 text file: expected CSV text, found byte "
                                         f"0x{data[err.start]:02x} that is not UTF-8", row=line)


def _header_problems(path: Path, header: list[str]) -> list[Problem]:
    expected = COLUMNS[path.name]
    problems = []
    seen: set[str] = set()
    for name in header:
        if name in seen:
            problems.append(_file_problem(path, f"duplicate column {name!r}: expected each of "
                                                f"{','.join(expected)} once", row=1, column=name))
        seen.add(name)
    missing = [c for c in expected if c not in seen]
    for name in (h for h in dict.fromkeys(header) if h not in expected):
        close = difflib.get_close_matches(name.strip().lower(), missing, n=1, cutoff=0.5)
        if close:
            missing.remove(close[0])
            message = f"unexpected column {name!r}: did you mean {close[0]!r}?"
        else:
            message = f"unexpected column {name!r}: expected only {','.join(expected)}"
        problems.append(_file_problem(path, message, row=1, column=name))
    problems += [_file_problem(path, f"missing column {name!r}: expected columns {','.join(expected)}, found "
                                     f"{','.join(header)}", row=1, column=name) for name in missing]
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


def _read_text(path: Path, problems: list[Problem]) -> _Text | None:
    """Records of ``path`` with the expected number of fields; every other finding is appended to ``problems``."""
    text, problem = _decode(path)
    if problem is not None:
        problems.append(problem)
        return None
    try:
        header = next(csv.reader(io.StringIO(text, newline="")))
        header_problems = _header_problems(path, header)
        if header_problems:
            problems += header_problems
            return None
        cells, lines, bad = _records(text, header)
    except csv.Error as err:
        problems.append(_file_problem(path, f"not a readable CSV file: {err}"))
        return None
    for line, fields in bad:
        unclosed = any("\n" in f or "\r" in f for f in fields)
        problems.append(Problem(
            str(path), line, None, f"expected {len(header)} comma-separated fields ({','.join(header)}), "
                                   f"found {len(fields)}" + ("; a quote (\") opened on this row is never closed, so "
                                                             "the lines after it were read as one field" if unclosed
                                                             else ""),
            participant=path.parent.name, procedure=fields[0] or None,
            trial=_as_trial(fields[1]) if len(fields) > 1 else None,
        ))
    cells = cells[list(COLUMNS[path.name])].reset_index(drop=True)
    return _Text(cells=cells, lines=lines, trials=_trial_keys(cells))


def _as_trial(value: str) -> int | None:
    try:
        number = float(value)
    except ValueError:
        return None
    return int(number) if number.is_integer() else None


def _trial_keys(cells: pd.DataFrame) -> pd.Series:
    """Each row's trial id when it reads as an integer (so problems can be tied to a trial), else <NA>."""
    number = pd.to_numeric(cells["trial"], errors="coerce")
    return number.where(np.floor(number) == number).astype("Int64")


# ------------------------------------------------------------------------------------------ cell and row checks


# A failure is (record index, column, kind, found value, message); cell failures get their message only when
# reported, because one problem is reported per (column, kind, trial) however many rows fail.
_FAILURE_COLUMNS = ["index", "column", "kind", "found", "message"]


def _cell_failures(name: str, text: _Text) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """Failing cells of one file, one per cell, from pandera's failure cases; and the coerced table when no cell
    fails."""
    cells = text.cells
    try:
        return pd.DataFrame(columns=_FAILURE_COLUMNS), SCHEMAS[name].to_schema().validate(cells, lazy=True)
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
    """Samples whose time is not after the previous sample of the same trial, in file order.

    ``forces`` holds the coerced rows that passed the cell checks, indexed by record.
    """
    groups = [forces["procedure"], forces["trial"]]
    previous = forces["t"].groupby(groups, sort=False).shift()
    previous_index = pd.Series(forces.index, index=forces.index).groupby(groups, sort=False).shift()
    bad = forces[(previous >= forces["t"]).to_numpy()]
    first = set(bad.drop_duplicates(["procedure", "trial"]).index)
    return pd.DataFrame([
        (i, "t", "order", row.t,
         f"time not strictly increasing within {row.procedure} trial {row.trial}: expected t > "
         f"{float(previous.at[i])!r} (row {text.lines[int(previous_index.at[i])]}), found {float(row.t)!r}"
         if i in first else None)
        for i, row in zip(bad.index, bad.itertuples(index=False))
    ], columns=_FAILURE_COLUMNS)


def _cell_message(name: str, column: str, kind: str, found: str) -> str:
    message = f"expected {SCHEMAS[name].to_schema().columns[column].description}, found {_found(found)}"
    return message + (_suggest(column, found) if kind.startswith("isin") else "")


def _row_problems(path: Path, text: _Text, failures: pd.DataFrame) -> list[Problem]:
    """One problem per (column, kind, trial): the first failing row, with the other rows listed after it."""
    if failures.empty:
        return []
    index = failures["index"].to_numpy(dtype=int)
    failures = failures.assign(
        line=text.lines[index], procedure=text.cells["procedure"].to_numpy()[index],
        trial=text.trials.to_numpy()[index],
    ).sort_values("line", kind="stable")
    problems = []
    for _, group in failures.groupby(["column", "kind", "procedure", "trial"], sort=False, dropna=False):
        first = group.iloc[0]
        message = first["message"] or _cell_message(path.name, first["column"], first["kind"], first["found"])
        if len(group) > 1:
            more = ", ".join(str(n) for n in group["line"].iloc[1:1 + _MORE_ROWS_SHOWN])
            more += ", ..." if len(group) > 1 + _MORE_ROWS_SHOWN else ""
            message += f" (also rows {more}: {len(group)} rows in all)"
        trial = first["trial"]
        problems.append(Problem(
            str(path), int(first["line"]), str(first["column"]), message, participant=path.parent.name,
            procedure=str(first["procedure"]) or None, trial=None if pd.isna(trial) else int(trial),
        ))
    return problems


# ---------------------------------------------------------------------------------------- one participant folder


@dataclass
class _Checked:
    participant: str
    problems: list[Problem]
    trials: pd.DataFrame | None  # coerced rows of trials.csv that passed the cell checks
    forces: pd.DataFrame | None


def _check_folder(folder: Path) -> _Checked:
    participant = folder.name
    if not folder.is_dir():
        return _Checked(participant, [Problem(str(folder), None, None, "not a folder: expected a participant "
                                              f"folder holding {TRIALS} and {FORCES}", participant)], None, None)
    if not any(folder.iterdir()):
        return _Checked(participant, [Problem(str(folder), None, None, f"empty folder: expected {TRIALS} and "
                                              f"{FORCES}", participant)], None, None)
    problems: list[Problem] = []
    texts = {name: _read_text(folder / name, problems) for name in (TRIALS, FORCES)}
    coerced: dict[str, pd.DataFrame | None] = {TRIALS: None, FORCES: None}
    for name, text in texts.items():
        if text is None:
            continue
        failures, coerced[name] = _cell_failures(name, text)
        if coerced[name] is None:
            # The rows left once the failing ones are gone pass the schema; validating them gives them its types.
            coerced[name] = SCHEMAS[name].to_schema().validate(text.cells.drop(index=failures["index"].unique()))
        if name == FORCES:
            failures = pd.concat([failures, _time_failures(text, coerced[name])], ignore_index=True)
        problems += _row_problems(folder / name, text, failures)
    if texts[TRIALS] is not None and texts[TRIALS].cells.empty:
        problems.append(Problem(str(folder / TRIALS), None, None, "no trials: expected at least one data row",
                                participant))
    if texts[TRIALS] is not None and texts[FORCES] is not None:
        problems += _cross_file_problems(folder, texts[TRIALS], texts[FORCES])
    problems.sort(key=lambda p: (Path(p.file).name != TRIALS, p.file, p.row or 0))
    return _Checked(participant, problems, coerced[TRIALS], coerced[FORCES])


def _cross_file_problems(folder: Path, trials: _Text, forces: _Text) -> list[Problem]:
    """Trials listed without samples, and samples of trials that ``trials.csv`` does not list."""
    trial_keys = pd.MultiIndex.from_arrays([trials.cells["procedure"], trials.trials])
    sample_keys = pd.MultiIndex.from_arrays([forces.cells["procedure"], forces.trials])
    participant = folder.name
    problems = []
    for i in np.flatnonzero(~trial_keys.isin(sample_keys) & trials.trials.notna().to_numpy()):
        procedure, trial = trial_keys[i]
        problems.append(Problem(str(folder / TRIALS), int(trials.lines[i]), None,
                                f"no samples: expected rows of {procedure} trial {trial} in {FORCES}, found none",
                                participant, procedure, int(trial)))
    orphan = ~sample_keys.isin(trial_keys) & forces.trials.notna().to_numpy()
    if orphan.any():
        frame = pd.DataFrame({"procedure": sample_keys.get_level_values(0)[orphan],
                              "trial": sample_keys.get_level_values(1)[orphan], "line": forces.lines[orphan]})
        for (procedure, trial), group in frame.groupby(["procedure", "trial"], sort=False):
            problems.append(Problem(
                str(folder / FORCES), int(group["line"].iloc[0]), "trial",
                f"samples without a trial: {len(group)} row(s) of {procedure} trial {trial} (lines "
                f"{group['line'].iloc[0]}-{group['line'].iloc[-1]}), expected a row for it in {TRIALS}",
                participant, procedure, int(trial)))
    return problems


def _assemble(checked: _Checked) -> pd.DataFrame:
    """The trials of one folder with no problem, in the trials.parquet layout."""
    if checked.trials is None or checked.forces is None or any(p.trial is None for p in checked.problems):
        return _empty_table()
    bad = {(p.procedure, p.trial) for p in checked.problems}
    trials = checked.trials[[key not in bad for key in zip(checked.trials["procedure"], checked.trials["trial"])]]
    if trials.empty:
        return _empty_table()
    forces = checked.forces.merge(trials[["procedure", "trial"]], on=["procedure", "trial"], how="inner")
    forces = forces.sort_values(["procedure", "trial"], kind="stable")  # keeps each trial's samples in file order
    trials = trials.sort_values(["procedure", "trial"]).reset_index(drop=True)
    bounds = np.flatnonzero(forces[["procedure", "trial"]].ne(forces[["procedure", "trial"]].shift()).any(axis=1))
    table = trials.assign(participant=checked.participant)
    for column in SAMPLE_COLUMNS:
        table[column] = np.split(forces[column].to_numpy(dtype=np.float64), bounds[1:])
    return table[list(TABLE_COLUMNS)]


def _empty_table() -> pd.DataFrame:
    table = pd.DataFrame({c: pd.Series(dtype=str) for c in TABLE_COLUMNS})
    table["trial"] = table["trial"].astype(np.int64)
    for column in SAMPLE_COLUMNS:
        table[column] = pd.Series(dtype=object)
    return table


def validate_participant(folder: str | Path) -> list[Problem]:
    """Every problem of one participant folder (empty list when it meets the contract)."""
    return _check_folder(Path(folder)).problems


def read_participant(folder: str | Path) -> tuple[pd.DataFrame, list[Problem]]:
    """The folder's valid trials (trials.parquet layout, ordered by procedure, trial) and its problems."""
    checked = _check_folder(Path(folder))
    return _assemble(checked), checked.problems


# ------------------------------------------------------------------------------------------------- raw roots


def participant_folders(path: str | Path) -> list[Path]:
    """The participant folders under ``path``: ``path`` itself if it holds raw CSVs or no subfolders, else its
    (non-hidden) subfolders, sorted by name."""
    path = Path(path)
    if not path.is_dir() or (path / TRIALS).exists() or (path / FORCES).exists():
        return [path]
    subfolders = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    return subfolders or [path]


def validate_path(path: str | Path) -> list[Problem]:
    """Every problem of a participant folder or of a raw root of participant folders."""
    path = Path(path)
    if not path.exists():
        return [Problem(str(path), None, None, "no such folder: expected a participant folder or a raw root")]
    if path.is_dir() and not any(path.iterdir()):
        return [Problem(str(path), None, None, f"empty folder: expected {TRIALS} and {FORCES}, or participant "
                                               "subfolders holding them")]
    return [p for folder in participant_folders(path) for p in validate_participant(folder)]


def load_raw(raw_dir: str | Path, *, on_invalid: str = "fail") -> tuple[pd.DataFrame, pd.DataFrame]:
    """All valid trials under ``raw_dir`` (ordered by participant, procedure, trial) and the issues table.

    ``on_invalid="fail"`` raises :class:`RawDataError` listing every problem; ``"skip"`` drops the trials with a
    problem (the whole participant for a problem not tied to one trial, e.g. a missing file or bad header) and
    returns the problems as the issues table. Raises too when nothing valid is left.
    """
    if on_invalid not in ("fail", "skip"):
        raise ValueError(f"data.on_invalid must be 'fail' or 'skip', found {on_invalid!r}")
    raw_dir = Path(raw_dir)
    problems = [] if raw_dir.is_dir() and any(raw_dir.iterdir()) else validate_path(raw_dir)
    tables = []
    for folder in [] if problems else participant_folders(raw_dir):
        checked = _check_folder(folder)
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


# ------------------------------------------------------------------------------------- fingerprints and hashes


def data_fingerprint(raw_dir: str | Path) -> dict:
    """``{"sha256": digest of every participant's CSV paths (relative) and bytes, "participants": [names]}``."""
    raw_dir = Path(raw_dir)
    folders = participant_folders(raw_dir)
    digest = hashlib.sha256()
    files = sorted(f for folder in folders for f in (folder / TRIALS, folder / FORCES) if f.is_file())
    for file in files:
        digest.update(file.relative_to(raw_dir).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(file.read_bytes()).digest())
    return {"sha256": digest.hexdigest(), "participants": [f.name for f in folders]}


def participant_trial_hashes(folder: str | Path) -> set[str]:
    """A sha256 per valid trial of its label (phrase, modifier, direction) and samples, independent of the folder
    name, the procedure and the trial id, so that a copied or renumbered participant is recognised."""
    table, _ = read_participant(folder)
    hashes = set()
    for row in table.itertuples(index=False):
        digest = hashlib.sha256("\0".join((row.phrase, row.modifier, row.direction)).encode())
        for column in SAMPLE_COLUMNS:
            digest.update(np.ascontiguousarray(getattr(row, column), dtype="<f8").tobytes())
        hashes.add(digest.hexdigest())
    return hashes


# ------------------------------------------------------------------------------------------ the authors' pickles


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle referring to anything but numpy arrays and plain Python values."""


def _allowed_globals() -> dict[tuple[str, str], object]:
    allowed: dict[tuple[str, str], object] = {}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):  # numpy 1 and numpy 2 spellings
        allowed[(module, "_reconstruct")] = multiarray._reconstruct
        allowed[(module, "scalar")] = multiarray.scalar
    for module in ("numpy.core.numeric", "numpy._core.numeric"):  # protocol 5 rebuilds arrays from raw bytes
        allowed[(module, "_frombuffer")] = numeric._frombuffer
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    for name in ("dict", "list", "tuple", "set", "frozenset", "str", "bytes", "bytearray", "int", "float",
                 "complex", "bool"):
        allowed[("builtins", name)] = getattr(builtins, name)
    # Protocol-2 pickles store a numpy array's bytes as _codecs.encode(text, "latin1").
    allowed[("_codecs", "encode")] = codecs.encode
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    """Admits only numpy array reconstruction and plain builtins; nothing else is ever imported or called."""

    _allowed = _allowed_globals()

    def find_class(self, module: str, name: str) -> object:
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refusing to load {module}.{name}: expected only numpy arrays and plain Python values") from None


def load_trial_pickle(path: str | Path) -> object:
    """Unpickle one trial file with the restricted unpickler (never runs code from the file)."""
    with open(path, "rb") as fh:
        return _RestrictedUnpickler(fh).load()


_PICKLE_KEYS = ("user_id", "trial_number", "force", "adverb", "first_cartesian_direction",
                "second_cartesian_direction")


def _word(value: object) -> str:
    return "" if value is None else str(value).strip().lower()


def _trial_from_pickle(path: Path) -> tuple[dict, np.ndarray]:
    """(trials.csv row + participant, 4xN samples) of one pickle; raises RawDataError naming the file."""
    def fail(message: str, column: str | None = None) -> RawDataError:
        return RawDataError([Problem(str(path), None, column, message)])

    try:
        data = load_trial_pickle(path)
    except Exception as err:  # untrusted bytes can fail in many ways; each is this file's problem
        raise fail(f"not a loadable trial pickle: {err}") from err
    if not isinstance(data, dict) or any(k not in data for k in _PICKLE_KEYS):
        found = sorted(map(str, data)) if isinstance(data, dict) else type(data).__name__
        raise fail(f"expected a dict with keys {', '.join(_PICKLE_KEYS)}, found {found}")
    try:
        user, number = int(data["user_id"]), int(data["trial_number"])
        force = np.asarray(data["force"], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise fail(f"expected integer user_id and trial_number and a numeric force array: {err}") from err
    if force.ndim != 2 or force.shape[0] != 4:
        raise fail(f"expected force as a 4xN array (t, Fx, Fy, Fz), found shape {force.shape}", "force")
    try:
        direction = compound_direction(_word(data["first_cartesian_direction"]),
                                       _word(data["second_cartesian_direction"]))
    except ValueError as err:
        raise fail(str(err), "first_cartesian_direction") from err
    modifier = _word(data["adverb"])
    directions = [w for w in (_word(data["first_cartesian_direction"]),
                              _word(data["second_cartesian_direction"])) if w]
    # The release's own phrase text when it has one; else the words read naturally ("quickly forward and right").
    phrase = str(data.get("phrase") or " ".join(filter(None, [modifier, " and ".join(directions)])))
    second = user >= 10
    row = {"participant": user - 10 if second else user,
           "procedure": "force_to_phrase" if second else "phrase_to_force",
           "trial": number, "phrase": phrase, "modifier": modifier, "direction": direction}
    return row, force


def import_pickles(src: str | Path, dest: str | Path) -> list[Path]:
    """Convert the authors' per-trial pickles under ``src`` (recursively) into ``dest/pNN/{trials,forces}.csv``.

    User ids 0-9 are participants p00-p09 in ``phrase_to_force``; ids >= 10 are ``force_to_phrase`` trials of
    participant ``user_id - 10``. Everything is converted and validated in a staging folder first; existing
    participant folders are never overwritten, and on any problem nothing is written. Returns the new folders.
    """
    src, dest = Path(src), Path(dest)
    files = sorted(p for p in src.rglob("*") if p.suffix in (".pkl", ".pickle") and p.is_file())
    if not files:
        raise RawDataError([Problem(str(src), None, None, "no pickle files: expected *.pkl trial files")])
    problems: list[Problem] = []
    trials: dict[str, list[tuple[dict, np.ndarray, Path]]] = {}
    for path in files:
        try:
            row, force = _trial_from_pickle(path)
        except RawDataError as err:
            problems += err.problems
            continue
        trials.setdefault(f"p{row.pop('participant'):02d}", []).append((row, force, path))
    problems += _duplicate_pickles(trials)
    problems += [Problem(str(dest / name), None, None, "participant folder exists: refusing to overwrite it")
                 for name in trials if (dest / name).exists()]
    if problems:
        raise RawDataError(problems, summary="problem(s) importing pickles; nothing was written")
    dest.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".import-", dir=dest))
    try:
        for name, items in sorted(trials.items()):
            _write_participant(staging / name, items)
            sources = {(row["procedure"], row["trial"]): path for row, _, path in items}
            problems += [  # name the folder it would have become and the pickle the row came from
                replace(p, file=str(dest / name / Path(p.file).name), participant=name,
                        message=f"{p.message} (from {sources.get((p.procedure, p.trial), src)})")
                for p in validate_participant(staging / name)
            ]
        if problems:
            raise RawDataError(problems, summary="problem(s) in the imported data; nothing was written")
        for name in sorted(trials):
            (staging / name).rename(dest / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return [dest / name for name in sorted(trials)]


def _duplicate_pickles(trials: dict[str, list[tuple[dict, np.ndarray, Path]]]) -> list[Problem]:
    problems = []
    for name, items in trials.items():
        seen: dict[tuple[str, int], Path] = {}
        for row, _, path in items:
            first = seen.setdefault((row["procedure"], row["trial"]), path)
            if first != path:
                problems.append(Problem(str(path), None, "trial_number", f"duplicate trial: {row['procedure']} "
                                        f"trial {row['trial']} of {name} is also in {first}"))
    return problems


def _write_participant(folder: Path, items: list[tuple[dict, np.ndarray, Path]]) -> None:
    items = sorted(items, key=lambda item: (item[0]["procedure"], item[0]["trial"]))
    trials = pd.DataFrame([row for row, _, _ in items], columns=list(TRIALS_COLUMNS))
    forces = pd.concat([
        pd.DataFrame({"procedure": row["procedure"], "trial": row["trial"], "t": force[0], "fx": force[1],
                      "fy": force[2], "fz": force[3]}, columns=list(FORCES_COLUMNS))
        for row, force, _ in items
    ], ignore_index=True)
    write_csv(folder / TRIALS, trials)
    write_csv(folder / FORCES, forces)

"""Read one raw CSV table as text, in pieces: decoding, the header and delimiter checks, and the records.

Where it sits: the first step of ``data/raw/<participant>/*.csv -> ingest``. :mod:`~forcelang.rawdata.validation`
reads each table through :func:`text_pieces` (a file ``CHUNK_BYTES`` of whole lines at a time, or in one piece when
it must be: quotes, stray carriage returns) or :func:`frame_text` (a data frame), and checks the :class:`Text` it
gets; a table that cannot be read as CSV at all raises :class:`Unreadable` with its problems. Files are only read.
"""

from __future__ import annotations

import csv
import difflib
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd
import pyarrow as pa_arrow
import pyarrow.compute as pc

from forcelang.rawdata.layout import open_regular
from forcelang.rawdata.problems import Problem, excerpt

#: forces.csv is read and checked this many bytes (whole lines) at a time, so memory stays a small multiple of the
#: file's typed rows however large it is.
CHUNK_BYTES = 2 << 20


@dataclass
class Text:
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


class Unreadable(Exception):
    """The table cannot be read as CSV; ``problems`` say why (and are its only problems)."""

    def __init__(self, problems: list[Problem]) -> None:
        super().__init__()
        self.problems = problems


class WholeText(Exception):
    """The table needs reading in one piece (quotes, stray carriage returns, a blank start)."""


def _decode(data: bytes, file: str, lines_before: int = 0, first: bool = True) -> str:
    """The text of ``data`` (a piece of a file after ``lines_before`` line breaks); raises :class:`Unreadable`
    when it cannot be read as CSV (binary, not UTF-8)."""
    if b"\0" in data:
        kind = "a zip/Excel file" if first and data.startswith(b"PK\x03\x04") else "binary data"
        line = lines_before + data[: data.index(b"\0")].count(b"\n") + 1
        raise Unreadable([Problem(file, line, None, f"not a CSV text file: expected comma-separated text, found "
                                                     f"{kind} (NUL byte); export the sheet as CSV")])
    try:
        return data.decode("utf-8-sig" if first else "utf-8")
    except UnicodeDecodeError as err:
        line = lines_before + data[: err.start].count(b"\n") + 1
        raise Unreadable([Problem(file, line, None, f"not a UTF-8 text file: expected CSV text, found byte "
                                                     f"0x{data[err.start]:02x} that is not UTF-8")]) from None


def _delimiter_problem(file: str, header: list[str]) -> Problem | None:
    """A header read as one field that another delimiter would split: the file uses ``;``, tab or ``|``."""
    if len(header) != 1:
        return None
    for delimiter, name in ((";", "';'"), ("\t", "tab"), ("|", "'|'")):
        if delimiter in header[0]:
            return Problem(file, 1, None, f"{Path(file).name} uses {name} as delimiter; expected ',' (columns "
                                          f"{excerpt(header[0].replace(delimiter, ','))}): save it as "
                                          "comma-separated CSV")
    return None


def _column(name: str) -> str | None:
    """A header field as the ``column`` of a problem: a short printable name, else None (the message quotes an
    excerpt of it)."""
    return name if len(name) <= 40 and name.isprintable() else None


def _header_problems(file: str, header: list[str], expected: tuple[str, ...]) -> list[Problem]:
    """One problem per duplicate, unexpected or missing column; one in all when the first line names none of the
    expected columns (it is no header: data, or another file), quoting a bounded excerpt of it once."""
    problems = []
    seen: set[str] = set()
    for name in header:
        if name in seen:
            problems.append(Problem(file, 1, _column(name), f"duplicate column {excerpt(name)}: expected each of "
                                                            f"{','.join(expected)} once"))
        seen.add(name)
    missing = [c for c in expected if c not in seen]
    found = excerpt(",".join(header))
    unexpected = []
    for name in (h for h in dict.fromkeys(header) if h not in expected):
        close = difflib.get_close_matches(name.strip().lower(), missing, n=1, cutoff=0.5) if len(name) <= 80 else []
        if close:
            missing.remove(close[0])
            message = f"unexpected column {excerpt(name)}: did you mean {close[0]!r}?"
        else:
            message = f"unexpected column {excerpt(name)}: expected only {','.join(expected)}"
        unexpected.append(Problem(file, 1, _column(name), message))
    if len(missing) == len(expected):
        return [Problem(file, 1, None, f"not a header line: expected the columns {','.join(expected)}, found "
                                       f"{found}")]
    problems += unexpected
    problems += [Problem(file, 1, name, f"missing column {name!r}: expected columns {','.join(expected)}, found "
                                        f"{found}") for name in missing]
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
        with os.fdopen(open_regular(data), "rb") as fh:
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


def text_pieces(data: str | bytes | Path, file: str, columns: tuple[str, ...], size: int | None) -> Iterator[Text]:
    """The records of ``data`` piece by piece; raises :class:`Unreadable` for a file that cannot be read as this
    table, :class:`WholeText` when it must be read in one piece (``size=None``)."""
    lines_before, records, header = 0, 0, None
    for k, piece in enumerate(_pieces(data, size)):
        if header is not None and not piece:
            continue
        text = piece if isinstance(piece, str) else _decode(piece, file, lines_before, first=k == 0)
        if k == 0:
            text = text.removeprefix("\ufeff")
            if not text.strip():
                if size is not None and len(piece) >= size:
                    raise WholeText
                raise Unreadable([Problem(file, None, None, f"empty file: expected a header line "
                                                             f"{','.join(columns)} and data rows")])
            try:
                header = next(csv.reader(io.StringIO(text, newline="")))
            except csv.Error as err:
                raise Unreadable([Problem(file, None, None, f"not a readable CSV file: {err}")]) from None
            problems = _header_problems(file, header, columns)
            if problems:
                delimiter = _delimiter_problem(file, header)
                raise Unreadable([delimiter] if delimiter else problems)
        unix = text.replace("\r\n", "\n")
        if '"' in unix or "\r" in unix:
            if size is not None:
                raise WholeText
            try:
                cells, numbers, bad = _csv_records(text, header)
            except csv.Error as err:
                raise Unreadable([Problem(file, None, None, f"not a readable CSV file: {err}")]) from None
        else:
            lines = unix.split("\n")
            if lines[-1] == "":
                lines.pop()
            cells, numbers, bad = _split_records(lines[1:] if k == 0 else lines, header, lines_before + 1 + (k == 0))
        del text, unix
        lines_before += piece.count(b"\n" if isinstance(piece, bytes) else "\n")
        cells = cells[list(columns)].set_axis(pd.RangeIndex(records, records + len(cells)))
        records += len(cells)
        yield Text(cells=cells, lines=numbers, trials=_trial_ids(cells), header=header, bad=bad)


def frame_text(frame: pd.DataFrame, file: str, columns: tuple[str, ...]) -> Text:
    """An in-memory table read as the CSV it would be written as: its cells as text, row i on line i + 2."""
    header = [str(c) for c in frame.columns]
    header_problems = _header_problems(file, header, columns)
    if header_problems:
        raise Unreadable(header_problems)
    cells = frame.set_axis(header, axis=1)[list(columns)].reset_index(drop=True)
    cells = cells.astype(object).where(cells.notna(), "").astype(str)
    return Text(cells=cells, lines=np.arange(2, len(cells) + 2), trials=_trial_ids(cells), header=header, bad=[])



_MAX_TRIAL = 2**62  # trial ids beyond this are not read as trials (they would not fit the issues table's int64)


def as_trial(value: str) -> int | None:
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


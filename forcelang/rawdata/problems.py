"""A finding in the raw data (:class:`Problem`) and the shape failures take before they become one.

Where it sits: under every reader of the raw CSVs (``data/raw/<participant>/*.csv -> ingest``):
:mod:`~forcelang.rawdata.csv_text` reads the text, :mod:`~forcelang.rawdata.plausibility` and
:mod:`~forcelang.rawdata.validation` check it, and all of them report a :class:`Problem` per finding; a failing
row is first a row of ``FAILURE_COLUMNS``, then one problem per (column, kind, trial) with the other rows listed
after (:func:`also`). Imports no other module of the package.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

#: How many further failing rows a problem lists after its first one.
MORE_ROWS_SHOWN = 5
#: How many characters of a file's text a problem quotes at most: a message names what was found, without copying
#: a file that is not what it should be (a secret, a binary, one endless line) into the terminal or a report.
EXCERPT_CHARS = 80


def excerpt(text: str, limit: int = EXCERPT_CHARS) -> str:
    """``text`` quoted for a message: escaped as :func:`repr` does (no control characters reach the terminal) and
    at most ``limit`` characters of it, with how long it was when it is cut."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def shown(text: str, limit: int = EXCERPT_CHARS) -> str:
    """``text`` as it is when it is short and printable, else its :func:`excerpt`: for text that is usually a
    plain word or message (a trial id, an error) but comes from a file."""
    return text if len(text) <= limit and text.isprintable() else excerpt(text, limit)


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


# A failure is (record index, column, kind, found value, message); cell failures get their message only when
# reported, because one problem is reported per (column, kind, trial) however many rows fail. Located failures add
# the record's line, procedure and trial.
FAILURE_COLUMNS = ["index", "column", "kind", "found", "message"]


def also(lines: Sequence[int], total: int) -> str:
    """`` (also rows 7, 9, ...: 12 rows in all)`` after the message of the first of ``total`` failing rows."""
    if total <= 1:
        return ""
    more = ", ".join(str(n) for n in lines[1:1 + MORE_ROWS_SHOWN]) + (", ..." if total > 1 + MORE_ROWS_SHOWN
                                                                      else "")
    return f" (also rows {more}: {total} rows in all)"

"""A SQLite tracking store that follows its folder when the project is moved or copied.

MLflow records every artifact location in the store as an absolute path: the experiment's artifact root
(``file:///<folder>/mlartifacts/forcelang``), each run's artifact URI, each logged model's location and each
registered version's storage location. A store that does not know it moved would read its artifacts from the old
folder (``No such artifact`` once that is gone) and, in a copy, write new ones into the original. MLflow keeps no
relative locations (it resolves a relative one against the working directory when it creates it, and reads one
against the working directory too), so forcelang rewrites the recorded folder instead, through SQL, as MLflow has no
API for it.

The folder the store was recorded in: the one above ``mlartifacts/`` in the artifact location of an experiment
forcelang created (``<folder>/mlartifacts/<experiment>``, :func:`forcelang.tracking_agent.open_parent`). When that
is not the folder holding the database (and not the same folder by another path, such as a symbolic link),
:func:`follow_move` rewrites every location under it to the same place under the database's folder, in one
transaction. Nothing imports mlflow here: a stage checks its store before its agent touches it.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import sys
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

ARTIFACTS_DIR = "mlartifacts"  # beside the database: <folder>/mlartifacts/<experiment>/...
BUSY_TIMEOUT_S = 30
#: The columns that hold artifact locations, with the rows they apply to (None: every row); tables and columns
#: this store's MLflow version does not have are left out.
LOCATIONS = (
    ("experiments", "artifact_location", None),
    ("runs", "artifact_uri", None),
    ("logged_models", "artifact_location", None),
    ("model_versions", "storage_location", None),
    ("model_versions", "source", None),
    ("trace_tags", "value", "key IN ('mlflow.artifactLocation', 'mlflow.trace.archiveLocation')"),
    ("workspaces", "default_artifact_root", None),
    ("workspaces", "trace_archival_location", None),
)


@dataclass(frozen=True)
class Move:
    """The store ``db`` was recorded in the folder(s) ``olds`` and points into ``new`` now; ``rows``: the artifact
    locations rewritten."""

    db: Path
    olds: tuple[Path, ...]
    new: Path
    rows: int

    def message(self) -> str:
        missing = "" if (self.new / ARTIFACTS_DIR).is_dir() else (
            f"; there is no {ARTIFACTS_DIR}/ beside it, so its earlier artifacts cannot be read until you copy the "
            "old folder's there")
        return (f"forcelang: the MLflow store {self.db} was recorded in {', '.join(map(str, self.olds))} (the project "
                f"was moved or copied); its {self.rows} artifact locations now point into {self.new}{missing}")


def _local_path(location: str) -> Path | None:
    """The absolute local path of an artifact location (``file:`` URI or plain path), None for any other."""
    parsed = urllib.parse.urlparse(location)
    if parsed.scheme == "file" and parsed.netloc in ("", "localhost"):
        path = urllib.parse.unquote(parsed.path)
    elif parsed.scheme == "" and location.startswith("/"):
        path = location
    else:
        return None
    return Path(path)


def _recorded_folders(con: sqlite3.Connection) -> set[Path]:
    """The folders above ``mlartifacts/`` of the experiments forcelang created (``<folder>/mlartifacts/<name>``)."""
    if not _columns(con, "experiments"):
        return set()
    found = set()
    for (location,) in con.execute("SELECT artifact_location FROM experiments WHERE artifact_location IS NOT NULL"):
        path = _local_path(str(location))
        if path is not None and len(path.parts) > 3 and path.parent.name == ARTIFACTS_DIR:
            found.add(path.parent.parent)
    return found


def _columns(con: sqlite3.Connection, table: str) -> set[str]:
    return {row[1] for row in con.execute(f"PRAGMA table_info('{table}')")}


def _same_folder(old: Path, new: Path, db: Path) -> bool:
    """Whether ``old`` is ``new`` by another path (a symbolic link, a bind mount): the store did not move."""
    if old == new or old.resolve() == new.resolve():
        return True
    try:
        return os.path.samefile(old / db.name, db)
    except OSError:
        return False


def _moved_from(con: sqlite3.Connection, db: Path) -> list[Path]:
    new = db.parent
    return sorted((old for old in _recorded_folders(con) if not _same_folder(old, new, db)),
                  key=lambda p: len(p.as_posix()), reverse=True)  # the deepest first, should one hold another


def _prefixes(old: Path, new: Path) -> list[tuple[str, str]]:
    """(old, new) prefixes of a location under ``old``: its ``file:`` URI (quoted as MLflow writes it, and
    unquoted) and its plain path."""
    pairs = {old.as_uri(): new.as_uri(), "file://" + old.as_posix(): new.as_uri(), old.as_posix(): new.as_posix()}
    return list(pairs.items())


def _rewritten(location: str, moves: list[tuple[str, str]]) -> str | None:
    for old, new in moves:
        if location == old or location.startswith(old + "/"):
            return new + location[len(old):]
    return None


def _rewrite(con: sqlite3.Connection, olds: list[Path], new: Path) -> int:
    moves = [pair for old in olds for pair in _prefixes(old, new)]
    count = 0
    for table, column, where in LOCATIONS:
        if column not in _columns(con, table):
            continue
        condition = f"{column} IS NOT NULL" + (f" AND {where}" if where else "")
        changed = [(value, rowid) for rowid, location in con.execute(f"SELECT rowid, {column} FROM {table} WHERE "
                                                                      f"{condition}")
                   if (value := _rewritten(str(location), moves)) is not None]
        con.executemany(f"UPDATE {table} SET {column} = ? WHERE rowid = ?", changed)
        count += len(changed)
    return count


def follow_move(db: str | Path) -> Move | None:
    """Re-root the SQLite store ``db`` if it was recorded in another folder (module docstring) and say so; None when
    the store is where it was recorded, does not exist or holds no experiment of forcelang's. Looks first without
    a write lock, so that the usual case never waits for a writer. Raises ``sqlite3.Error`` or ``OSError`` when the
    store cannot be read or written (a read-only copy)."""
    db = Path(os.path.abspath(db))
    if not db.is_file():
        return None
    with _connect(db, read_only=True) as con:
        if not _moved_from(con, db):
            return None
    with _connect(db, read_only=False) as con:
        con.execute("BEGIN IMMEDIATE")  # another process may be at it too: decide again under the write lock
        try:
            olds = _moved_from(con, db)
            rows = _rewrite(con, olds, db.parent) if olds else 0
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
    return Move(db, tuple(olds), db.parent, rows) if olds else None


def _connect(db: Path, *, read_only: bool) -> contextlib.closing[sqlite3.Connection]:
    """A connection to ``db`` in autocommit mode (transactions are explicit), closed on exit."""
    uri = f"{db.as_uri()}?mode=ro" if read_only else db.as_uri()
    return contextlib.closing(sqlite3.connect(uri, uri=True, timeout=BUSY_TIMEOUT_S, isolation_level=None))


_PRINTED: set[str] = set()


def follow_move_or_warn(db: str | Path) -> Move | None:
    """:func:`follow_move`, its message on stderr; a store that cannot be checked or re-rooted is one warning line
    (once per process), and reading goes on from the locations it records."""
    try:
        move = follow_move(db)
    except (sqlite3.Error, OSError) as exc:
        line = (f"forcelang: could not check or re-root the MLflow store {db} ({type(exc).__name__}: {exc}); "
                "`forcelang reroot-store` does it once the store is writable")
        if line not in _PRINTED:
            _PRINTED.add(line)
            print(line, file=sys.stderr)
        return None
    if move is not None:
        print(move.message(), file=sys.stderr)
    return move


def locations(db: str | Path) -> Iterator[str]:
    """Every artifact location the store ``db`` records (:data:`LOCATIONS`), for a look at where they point."""
    with _connect(Path(os.path.abspath(db)), read_only=True) as con:
        for table, column, where in LOCATIONS:
            if column in _columns(con, table):
                condition = f"{column} IS NOT NULL" + (f" AND {where}" if where else "")
                yield from (str(v) for (v,) in con.execute(f"SELECT {column} FROM {table} WHERE {condition}"))

"""The importer of the authors' per-trial pickle release (SPEC §2): ``*.pkl`` trials -> participant folders.

Where it sits: before ``raw``: ``forcelang import-pickles`` (and ``add-participant`` for a pickle release) writes
``data/raw/pNN/{trials,forces}.csv`` from the pickles, which ``ingest`` then reads like any other participant. The
pickles are untrusted bytes: they are read by an allow-list unpickler that builds numpy arrays and plain Python
values and refuses everything else, and what would be written is validated before anything is.
"""

from __future__ import annotations

import importlib
import pickle
import shutil
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from forcelang.io import write_csv
from forcelang.rawdata.loading import RawDataError
from forcelang.rawdata.validation import FORCES, TRIALS, Problem, validate_participant
from forcelang.schemas import FORCES_COLUMNS, TRIALS_COLUMNS
from forcelang.vocab import compound_direction


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle referring to anything but numpy arrays and plain Python values."""


_NUMPY_PACKAGES = ("numpy.core", "numpy._core")  # where numpy 1 and numpy 2 pickles name the same functions
#: The globals a trial pickle may name, as the stream spells them: numpy array reconstruction (protocol 5 rebuilds
#: arrays from raw bytes with _frombuffer; protocol-2 pickles store their bytes as _codecs.encode(text, "latin1"))
#: and plain builtins. They are looked up by these names only once the stream asks for one of them.
_ALLOWED: frozenset[tuple[str, str]] = frozenset(
    [(f"{package}.multiarray", name) for package in _NUMPY_PACKAGES for name in ("_reconstruct", "scalar")]
    + [(f"{package}.numeric", "_frombuffer") for package in _NUMPY_PACKAGES]
    + [("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")]
    + [("builtins", name) for name in ("dict", "list", "tuple", "set", "frozenset", "str", "bytes", "bytearray",
                                       "int", "float", "complex", "bool")]
)


class _RestrictedUnpickler(pickle.Unpickler):
    """Admits only numpy array reconstruction and plain builtins; nothing else is ever imported or called."""

    def find_class(self, module: str, name: str) -> object:
        if (module, name) not in _ALLOWED:
            raise UnsafePickleError(
                f"refusing to load {module}.{name}: expected only numpy arrays and plain Python values")
        with warnings.catch_warnings():
            # numpy 2 still serves the numpy 1 names of older pickles (numpy.core.*), warning that code should move
            # to numpy._core; a pickle is data, not code that could move.
            warnings.simplefilter("ignore", DeprecationWarning)
            return getattr(importlib.import_module(module), name)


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

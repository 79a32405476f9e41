"""The importer of the authors' per-trial pickle release (docs/method.md §2): ``*.pkl`` trials -> participant folders.

Where it sits: before ``raw``: ``forcelang import-pickles`` (and ``add-participant`` for a pickle release) writes
``data/raw/pNN/{trials,forces}.csv`` from the pickles, which ``ingest`` then reads like any other participant. The
pickles are untrusted bytes: they are read by an allow-list unpickler that builds numpy arrays and plain Python
values and refuses everything else, and what would be written is validated before anything is.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import pickle
import shutil
import tempfile
import typing
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from forcelang.io import write_csv
from forcelang.rawdata.layout import NotRegularFile, open_regular, special_kind
from forcelang.rawdata.loading import RawDataError
from forcelang.rawdata.problems import shown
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


class _ArrayType:
    """What ``numpy.ndarray`` unpickles to: the array type ``_reconstruct`` is handed, never a callable one
    (``ndarray(shape)`` would allocate any shape the stream names)."""

    def __call__(self, *args: object, **kwargs: object) -> object:
        raise UnsafePickleError("refusing to call numpy.ndarray: arrays are rebuilt only through _reconstruct")


_ARRAY_TYPE = _ArrayType()
_OBJECT_FLAGS = 0x01 | 0x02 | 0x04  # NPY_ITEM_REFCOUNT/HASOBJECT, NPY_LIST_PICKLE, NPY_ITEM_IS_POINTER
_COPIES = ("dict", "list", "tuple", "set", "frozenset", "str", "bytes", "bytearray")  # results sized by len()


class _Budget:
    """What one pickle may build, bounded by its own size: an array's bytes arrive in the stream, so no array may
    declare more bytes than the file holds, and everything built by calls together at most twice that (a
    protocol-2 array's bytes are built once as bytes, once as the array). Checked before numpy allocates."""

    def __init__(self, size: int) -> None:
        self.size, self.left = size, 2 * size

    def array(self, shape: object, dtype: object, what: str) -> tuple[tuple[int, ...], np.dtype]:
        """(shape, dtype) of an array about to be allocated, after charging its bytes."""
        if not isinstance(shape, tuple):
            shape = (shape,)
        if not all(type(n) is int and n >= 0 for n in shape):
            raise UnsafePickleError(f"{what}: expected a shape of non-negative integers, found {_short(shape)}")
        dtype = self.dtype(dtype, what)
        self.charge(int(np.prod(shape, dtype=object)) * dtype.itemsize, f"{what} of shape {shape} {dtype}")
        return shape, dtype

    def dtype(self, dtype: object, what: str) -> np.dtype:
        if not isinstance(dtype, np.dtype):
            dtype = _numpy_dtype(dtype, budget=self)
        if dtype.hasobject or dtype.flags & _OBJECT_FLAGS:
            raise UnsafePickleError(f"{what}: refusing the object dtype {dtype}: expected numbers or text")
        self.charge(0, what, single=dtype.itemsize)
        return dtype

    def charge(self, nbytes: int, what: str, *, single: int | None = None) -> None:
        single = nbytes if single is None else single
        if single > self.size or nbytes > self.left:
            raise UnsafePickleError(f"{what} would take {max(single, nbytes)} bytes, more than the "
                                    f"{self.size}-byte pickle can hold")
        self.left -= nbytes


def _short(value: object, limit: int = 60) -> str:
    """A bounded description of an untrusted value (its repr could be any size)."""
    if isinstance(value, (str, bytes, int, float, bool, type(None))):
        text = repr(value)
    elif isinstance(value, tuple) and len(value) <= 8 and all(isinstance(v, (int, float)) for v in value):
        text = repr(value)
    else:
        text = type(value).__name__
    return text if len(text) <= limit else text[:limit] + "..."


def _numpy_dtype(obj: object, align: object = False, copy: object = True, *, budget: _Budget) -> np.dtype:
    """``numpy.dtype`` as pickles call it, always a copy: building one of numpy's shared dtypes would let the
    stream's state change it for the whole process."""
    if not isinstance(obj, (str, bytes)):
        raise UnsafePickleError(f"numpy.dtype: expected a type code, found {_short(obj)}")
    dtype = np.dtype(obj, align=bool(align), copy=True)
    return budget.dtype(dtype, "numpy.dtype")


def _guarded(name: str, real: object, budget: _Budget) -> object:
    """The callable the stream gets for an allowed global: the real one, behind checks of its arguments and of
    the size of what it would build."""
    if name == "ndarray":
        return _ARRAY_TYPE
    if name == "dtype":
        return lambda *args: _numpy_dtype(*args, budget=budget)
    if name == "_reconstruct":
        def reconstruct(subtype: object, shape: object, dtype: object) -> np.ndarray:
            if subtype is not _ARRAY_TYPE:
                raise UnsafePickleError(f"_reconstruct: expected numpy.ndarray, found {_short(subtype)}")
            shape, dtype = budget.array(shape, dtype, "array")
            return real(np.ndarray, shape, dtype)
        return reconstruct
    if name == "_frombuffer":
        def frombuffer(buf: object, dtype: object, shape: object, *rest: object) -> np.ndarray:
            shape, dtype = budget.array(shape, dtype, "array")
            return real(buf, dtype, shape, *rest)
        return frombuffer
    if name == "scalar":
        def scalar(dtype: object, *args: object) -> object:
            return real(budget.dtype(dtype, "numpy scalar"), *args)
        return scalar
    if name == "encode":
        def encode(text: object, encoding: object = "utf-8", *rest: object) -> bytes:
            if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
                raise UnsafePickleError(f"_codecs.encode: expected (text, 'latin1'), found {_short(encoding)}")
            budget.charge(len(text), "_codecs.encode")
            return real(text, encoding, *rest)
        return encode

    def builtin(*args: object) -> object:
        if name in ("bytes", "bytearray") and args and isinstance(args[0], int):
            raise UnsafePickleError(f"refusing {name}({_short(args[0])}): a size, not data from the stream")
        if name in ("str", "int", "float", "complex", "bool") and not all(
                isinstance(a, (str, bytes, bytearray, int, float, complex)) for a in args):
            raise UnsafePickleError(f"refusing {name}() of {', '.join(_short(a) for a in args)}")
        result = real(*args)
        budget.charge(len(result) if name in _COPIES else 0, f"builtins.{name}")
        return result
    return builtin


class _RestrictedUnpickler(pickle._Unpickler):  # the Python implementation: its BUILD can be checked
    """Admits only numpy array reconstruction and plain builtins, with the size of every array and of everything
    built bounded by the pickle's own size; nothing else is ever imported or called.

    Arrays are allocated at three places, each checked before: ``_reconstruct(ndarray, shape, dtype)``,
    ``_frombuffer(bytes, dtype, shape, order)`` and ``ndarray.__setstate__((version, shape, dtype, fortran,
    data))``, the BUILD opcode, which is why this is the Python unpickler: the C one calls ``__setstate__``
    directly. BUILD is admitted only on arrays and dtypes, object dtypes never.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file: typing.BinaryIO, size: int) -> None:
        super().__init__(file)
        self._budget = _Budget(size)

    def find_class(self, module: str, name: str) -> object:
        if (module, name) not in _ALLOWED:
            raise UnsafePickleError(
                f"refusing to load {module}.{name}: expected only numpy arrays and plain Python values")
        with warnings.catch_warnings():
            # numpy 2 still serves the numpy 1 names of older pickles (numpy.core.*), warning that code should move
            # to numpy._core; a pickle is data, not code that could move.
            warnings.simplefilter("ignore", DeprecationWarning)
            real = getattr(importlib.import_module(module), name)
        return _guarded(name, real, self._budget)

    def load_build(self) -> None:
        state, inst = self.stack[-1], self.stack[-2]
        if isinstance(inst, np.ndarray):
            if not isinstance(state, tuple) or len(state) not in (4, 5):
                raise UnsafePickleError(f"array state: expected (version, shape, dtype, fortran, data), "
                                        f"found {_short(state)}")
            self._budget.array(state[-4], state[-3], "array")
        elif not isinstance(inst, np.dtype):
            raise UnsafePickleError(f"refusing to set the state of a {type(inst).__name__}")
        super().load_build()
        if isinstance(inst, np.dtype):
            self._budget.dtype(inst, "numpy.dtype")

    dispatch[pickle.BUILD[0]] = load_build


def load_trial_pickle(path: str | Path) -> object:
    """Unpickle one trial file with the restricted unpickler (never runs code from the file; builds nothing larger
    than the file could hold)."""
    return _unpickle(Path(path).read_bytes())


def _unpickle(data: bytes) -> object:
    return _RestrictedUnpickler(io.BytesIO(data), len(data)).load()


_PICKLE_KEYS = ("user_id", "trial_number", "force", "adverb", "first_cartesian_direction",
                "second_cartesian_direction")


#: The largest user id or trial number: ids are small counters; a larger one is a damaged or foreign file.
MAX_ID = 10**9


def _id_problem(value: object, key: str) -> str | None:
    """Why ``value`` is no user id / trial number (a non-negative integer below :data:`MAX_ID`), or None."""
    integral = isinstance(value, (int, np.integer)) or (
        isinstance(value, (float, np.floating)) and np.isfinite(value) and float(value).is_integer())
    if isinstance(value, (bool, np.bool_)) or not integral or not 0 <= value < MAX_ID:
        return f"expected {key} as a non-negative integer below {MAX_ID}, found {_short(value)}"
    return None


#: How deep the walk of a force goes into nested lists and tuples: numpy converts at most 64 dimensions, and a
#: force has 2.
_MAX_DEPTH = 32
_END = object()
_EXPECTED_FORCE = "expected force as a 4xN array (t, Fx, Fy, Fz)"


def _conversion_problem(value: object, size: int) -> str | None:
    """Why converting ``value`` to a float64 array would build more than a ``size``-byte pickle can hold, or None.

    The array the loader builds is charged like everything the stream builds: at most twice the pickle's bytes
    (so float32 arrays and lists of pickled floats fit, while a list shared by memo references, which costs the
    stream two bytes per reference, does not). The count is what :func:`numpy.asarray` would read: every number
    of nested lists and tuples, a shared object once per reference, an array by its size, and one per container
    so that walking empty or shared containers is bounded too. The walk keeps one iterator per level and stops as
    soon as the count is over the limit, so it costs at most the limit's steps whatever the structure."""
    limit = 2 * size // np.dtype(np.float64).itemsize
    count, stack = 0, [iter((value,))]
    while stack and count <= limit:
        item = next(stack[-1], _END)
        if item is _END:
            stack.pop()
        elif isinstance(item, np.ndarray):
            count += max(item.size, 1)
        elif isinstance(item, (list, tuple)):
            count += 1
            stack.append(iter(item))
            if len(stack) > _MAX_DEPTH + 1:
                return f"{_EXPECTED_FORCE}, found lists nested over {_MAX_DEPTH} deep"
        else:
            count += 1
    if count <= limit:
        return None
    return (f"force would take at least {count * 8} bytes as float64 numbers (more than {limit} values, a shared "
            f"list counted once per reference), more than the {size}-byte pickle can hold")


def _force_array(value: object, size: int) -> np.ndarray | str:
    """The 4xN float64 force array of a pickle's ``force`` (an array, or 4 rows of numbers), or what is wrong
    with it. Before converting, its shape is checked (by ``len``, a step per row) and its size charged against
    the pickle's bytes (:func:`_conversion_problem`): rows sharing one object could otherwise make a huge array
    from a small file. Only then are the rows' items looked at."""
    problem = _shape_problem(value) or _conversion_problem(value, size) or _item_problem(value)
    return problem or np.asarray(value, dtype=np.float64)


def _shape_problem(value: object) -> str | None:
    """Why ``value`` is not a 4xN array or 4 rows (lists, tuples, 1-D arrays) of one length, or None."""
    if isinstance(value, np.ndarray):
        return None if value.ndim == 2 and value.shape[0] == 4 else f"{_EXPECTED_FORCE}, found shape {value.shape}"
    if not isinstance(value, (list, tuple)) or len(value) != 4:
        return f"{_EXPECTED_FORCE}, found {_short(value)}"
    lengths = {len(r) if isinstance(r, (list, tuple)) or (isinstance(r, np.ndarray) and r.ndim == 1) else -1
               for r in value}
    if len(lengths) != 1 or -1 in lengths:
        return f"{_EXPECTED_FORCE}, found 4 rows that are not numbers of one length"
    return None


def _item_problem(value: object) -> str | None:
    """Why the rows of a well-shaped force hold something other than numbers, or None."""
    rows = [value] if isinstance(value, np.ndarray) else list(value)
    if not all(isinstance(x, (int, float, np.number)) for r in rows if not isinstance(r, np.ndarray) for x in r):
        return f"{_EXPECTED_FORCE}, found a row with something other than numbers"
    kinds = {r.dtype.kind for r in rows if isinstance(r, np.ndarray)}
    if kinds - set("iuf"):
        return f"{_EXPECTED_FORCE} of numbers, found an array of kind {''.join(sorted(kinds))!r}"
    return None


def _word(value: object) -> str:
    return "" if value is None else str(value).strip().lower()


def _trial_from_pickle(path: Path) -> tuple[dict, np.ndarray]:
    """(trials.csv row + participant, 4xN samples) of one pickle; raises RawDataError naming the file."""
    def fail(message: str, column: str | None = None) -> RawDataError:
        return RawDataError([Problem(str(path), None, column, message)])

    kind = special_kind(path)
    if kind is not None:
        raise fail(f"{kind}: expected a trial pickle, a regular file; it was not read")
    try:
        with os.fdopen(open_regular(path), "rb") as fh:
            raw = fh.read()
        data = _unpickle(raw)
    except NotRegularFile as err:  # swapped since it was looked at
        raise fail(f"{err.kind}: expected a trial pickle, a regular file; it was not read") from None
    except Exception as err:  # untrusted bytes can fail in many ways; each is this file's problem
        # Bounded: a message may quote the stream (float() of a long string quotes all of it).
        raise fail(f"not a loadable trial pickle: {shown(str(err), 200)}") from err
    if not isinstance(data, dict) or any(k not in data for k in _PICKLE_KEYS):
        found = sorted(map(_short, data))[:20] if isinstance(data, dict) else type(data).__name__
        raise fail(f"expected a dict with keys {', '.join(_PICKLE_KEYS)}, found {found}")
    for key in ("user_id", "trial_number"):
        problem = _id_problem(data[key], key)
        if problem:
            raise fail(problem, key)
    user, number = int(data["user_id"]), int(data["trial_number"])
    force = _force_array(data["force"], len(raw))
    if isinstance(force, str):
        raise fail(force, "force")
    for key in ("adverb", "first_cartesian_direction", "second_cartesian_direction", "phrase"):
        if not isinstance(data.get(key), (str, type(None))):
            raise fail(f"expected {key} as text, found {_short(data[key])}", key)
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
    participant ``user_id - 10``; both must be non-negative integers below :data:`MAX_ID` (an integral float
    counts, a bool does not). Everything is converted and validated in a staging folder beside ``dest`` (in its
    nearest existing parent, so the folders move in by rename) before ``dest`` is touched; existing participant
    folders are never overwritten, and on any problem nothing is written: a ``dest`` that did not exist still does
    not, one that did is unchanged. Each pickle may build arrays only as large as its own bytes could hold.
    Returns the new folders.
    """
    src, dest = Path(src), Path(dest)
    files = sorted(p for p in src.rglob("*") if p.suffix in (".pkl", ".pickle") and not p.is_dir())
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
    base = next(parent for parent in dest.absolute().parents if parent.is_dir())
    staging = Path(tempfile.mkdtemp(prefix=".forcelang-import-", dir=base))  # beside DEST: renames stay atomic
    made: list[Path] = []  # DEST and the folders above it this import creates, to remove if it fails
    moved: list[Path] = []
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
        made = [d for d in (dest.absolute(), *dest.absolute().parents) if not d.exists()][::-1]
        dest.mkdir(parents=True, exist_ok=True)
        for name in sorted(trials):
            (staging / name).rename(dest / name)
            moved.append(dest / name)
    except BaseException:
        for folder in moved:  # a failure while moving in: take back what was moved, leave DEST as it was
            shutil.rmtree(folder, ignore_errors=True)
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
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

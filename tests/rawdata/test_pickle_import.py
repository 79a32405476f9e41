"""``import_pickles``: the authors' per-trial pickle release (docs/method.md §2) -> the raw layout, via a restricted unpickler.

The tests build such pickles themselves: both procedures, compound directions, empty adverbs, old and new pickle
protocols, and pickles that try to run code or load other classes (which must be refused without running)."""

from __future__ import annotations

import collections
import io
import tracemalloc
import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import SPECIAL_KINDS, make_special
from forcelang.cli import app
from forcelang.rawdata import pickle_import
from forcelang.rawdata import RawDataError, import_pickles, load_raw, load_trial_pickle, validate_participant


def _force(n: int, scale: float) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([t, scale * t, -scale * t, np.full(n, 0.25)])


def _trial(user: int, number: int, adverb: str, first: str, second: str, **extra) -> dict:
    return {"user_id": user, "trial_number": number, "force": _force(5 + number, 2.0 + user),
            "adverb": adverb, "first_cartesian_direction": first, "second_cartesian_direction": second, **extra}


def _dump(folder: Path, name: str, obj: object, protocol: int = pickle.HIGHEST_PROTOCOL) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


@pytest.fixture
def release(tmp_path: Path) -> Path:
    src = tmp_path / "release"
    _dump(src, "0__0__left.pkl", _trial(0, 0, "", "left", ""))
    _dump(src, "0__1__quickly_forward_right.pkl", _trial(0, 1, "quickly", "forward", "right"), protocol=2)
    _dump(src / "nested", "0__2.pkl", _trial(0, 2, "Slowly", "up", "left", phrase="slowly up and left please"))
    _dump(src, "1__0.pkl", _trial(1, 0, "greatly", "down", None))
    _dump(src, "10__0.pkl", _trial(10, 0, "", "backward", "down"))  # force_to_phrase of participant 0
    _dump(src, "11__3.pkl", _trial(11, 3, "softly", "right", "up"), protocol=4)
    return src


def test_import_writes_valid_participant_folders(tmp_path, release):
    dest = tmp_path / "raw"
    folders = import_pickles(release, dest)
    assert folders == [dest / "p00", dest / "p01"]
    assert sorted(p.name for p in dest.iterdir()) == ["p00", "p01"]  # no staging folder left behind
    for folder in folders:
        assert validate_participant(folder) == []
    trials = pd.read_csv(dest / "p00" / "trials.csv", keep_default_na=False)
    assert trials.to_dict("records") == [
        {"procedure": "force_to_phrase", "trial": 0, "phrase": "backward and down", "modifier": "",
         "direction": "backward-down"},
        {"procedure": "phrase_to_force", "trial": 0, "phrase": "left", "modifier": "", "direction": "left"},
        {"procedure": "phrase_to_force", "trial": 1, "phrase": "quickly forward and right", "modifier": "quickly",
         "direction": "forward-right"},
        {"procedure": "phrase_to_force", "trial": 2, "phrase": "slowly up and left please", "modifier": "slowly",
         "direction": "left-up"},
    ]
    p01 = pd.read_csv(dest / "p01" / "trials.csv", keep_default_na=False)
    assert list(zip(p01["procedure"], p01["trial"], p01["direction"])) == [
        ("force_to_phrase", 3, "right-up"), ("phrase_to_force", 0, "down")]
    table, issues = load_raw(dest)
    assert issues.empty and len(table) == 6
    row = table[(table["participant"] == "p01") & (table["procedure"] == "force_to_phrase")].iloc[0]
    expected = _force(8, 13.0)
    for i, column in enumerate(("t", "fx", "fy", "fz")):
        np.testing.assert_array_equal(row[column], expected[i])  # exact round trip through the CSV text


def test_existing_participant_folders_are_not_overwritten(tmp_path, release):
    dest = tmp_path / "raw"
    (dest / "p01").mkdir(parents=True)
    (dest / "p01" / "trials.csv").write_text("keep me\n")
    with pytest.raises(RawDataError, match="refusing to overwrite") as err:
        import_pickles(release, dest)
    assert str(dest / "p01") in str(err.value)
    assert sorted(p.name for p in dest.iterdir()) == ["p01"]  # p00 was not written either
    assert (dest / "p01" / "trials.csv").read_text() == "keep me\n"


def test_malicious_pickle_is_refused_without_running(tmp_path, release):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    bad = _dump(release, "evil.pkl", {"user_id": 0, "trial_number": 9, "force": Exploit()})
    dest = tmp_path / "raw"
    with pytest.raises(RawDataError) as err:
        import_pickles(release, dest)
    assert not marker.exists()
    assert f"{bad}: " in str(err.value) and "refusing to load" in str(err.value) and "system" in str(err.value)
    assert not dest.exists()
    with pytest.raises(pickle.UnpicklingError):
        load_trial_pickle(bad)
    assert not marker.exists()


def test_other_classes_and_bad_contents_are_reported_per_file(tmp_path):
    src = tmp_path / "release"
    _dump(src, "ordered.pkl", collections.OrderedDict(_trial(0, 0, "", "left", "")))
    _dump(src, "list.pkl", [1, 2, 3])
    _dump(src, "left_right.pkl", _trial(1, 0, "", "left", "right"))
    _dump(src, "shape.pkl", {**_trial(2, 0, "", "up", ""), "force": np.zeros((10, 4))})
    (src / "truncated.pkl").write_bytes(pickle.dumps(_trial(3, 0, "", "up", ""))[:40])
    _dump(src, "a.pkl", _trial(4, 1, "", "up", ""))
    _dump(src, "b.pkl", _trial(4, 1, "", "down", ""))
    _dump(src, "adverb.pkl", _trial(5, 0, "gently", "up", ""))
    with pytest.raises(RawDataError) as err:
        import_pickles(src, tmp_path / "raw")
    by_file = {Path(p.file).name: p.message for p in err.value.problems}
    assert "refusing to load collections.OrderedDict" in by_file["ordered.pkl"]
    assert "expected a dict" in by_file["list.pkl"]
    assert "no MVV direction" in by_file["left_right.pkl"]
    assert "4xN" in by_file["shape.pkl"]
    assert "not a loadable trial pickle" in by_file["truncated.pkl"]
    assert "duplicate trial" in by_file["b.pkl"]
    assert "adverb.pkl" not in by_file  # its problem shows up only when validating what would be written
    assert not (tmp_path / "raw").exists()
    for name in ("ordered", "list", "left_right", "shape", "truncated", "b"):
        (src / f"{name}.pkl").unlink()
    with pytest.raises(RawDataError, match="nothing was written") as err:
        import_pickles(src, tmp_path / "raw")
    [problem] = err.value.problems
    assert problem.column == "modifier" and "found 'gently'" in problem.message and problem.row == 2
    assert problem.file == str(tmp_path / "raw" / "p05" / "trials.csv") and str(src / "adverb.pkl") in str(problem)
    assert not (tmp_path / "raw").exists()  # a failed import leaves no DEST behind, and no staging folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["release"]


def test_import_pickles_command(tmp_path, release):
    result = CliRunner().invoke(app, ["import-pickles", str(release), str(tmp_path / "raw")])
    assert result.exit_code == 0, result.output
    assert "wrote 2 participant folder(s)" in result.output
    result = CliRunner().invoke(app, ["validate", str(tmp_path / "raw")])
    assert result.exit_code == 0, result.output


def test_numpy_1_pickles_load_without_warnings(tmp_path):
    """Pickles written by numpy 1 name numpy.core.*, which numpy 2 serves with a deprecation warning for code."""
    force = _force(6, 3.0)
    old_reconstruct = pickle.dumps(force, protocol=2).replace(b"cnumpy._core.", b"cnumpy.core.")
    assert b"cnumpy.core.multiarray\n_reconstruct\n" in old_reconstruct
    frombuffer, args = force.__reduce_ex__(5)  # protocol 5: the array's bytes handed to numpy's _frombuffer

    class FromBuffer(pickle.Pickler):
        def reducer_override(self, obj):
            return (frombuffer, (bytes(args[0]), *args[1:])) if obj is force else NotImplemented

    stream = io.BytesIO()
    FromBuffer(stream, protocol=3).dump(force)  # protocol 3 spells globals as text lines: renamable here
    old_frombuffer = stream.getvalue().replace(b"cnumpy._core.", b"cnumpy.core.")
    assert b"cnumpy.core.numeric\n_frombuffer\n" in old_frombuffer
    for name, data in (("reconstruct.pkl", old_reconstruct), ("frombuffer.pkl", old_frombuffer)):
        (tmp_path / name).write_bytes(data)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            loaded = load_trial_pickle(tmp_path / name)
        np.testing.assert_array_equal(loaded, force)
        assert type(loaded) is np.ndarray


class _Crafted(pickle.Pickler):
    """Pickles ``_trial(...)`` with its force replaced by ``reduce`` -- any (callable, args[, state]) a hostile
    file could hold, spelled the way numpy's own pickles spell them."""

    def __init__(self, stream, reduce):
        super().__init__(stream, protocol=4)
        self.reduce = reduce

    def reducer_override(self, obj):
        return self.reduce if obj is _MARK else NotImplemented


_MARK = object()
_RECONSTRUCT = np._core.multiarray._reconstruct
_FROMBUFFER = np._core.numeric._frombuffer
_SHARED = [[0.5] * 1000] * 1000  # a million references to one list: a few kB pickled


@pytest.mark.parametrize("reduce, refused", [
    ((_RECONSTRUCT, (np.ndarray, (4, 3_000_000), b"d")), "more than the"),  # a (4, 3e6) array its bytes cannot hold
    ((_RECONSTRUCT, (np.ndarray, (0,), b"b"), (1, (4, 3_000_000), np.dtype("f8"), False, b"\0" * 8)),
     "more than the"),  # the state names a shape its bytes do not fill
    ((_FROMBUFFER, (b"\0" * 32, np.dtype("f8"), (4, 3_000_000), "C")), "more than the"),
    ((np.ndarray, ((4, 3_000_000),)), "refusing to call numpy.ndarray"),
    ((bytes, (10**9,)), "refusing bytes(1000000000)"),
    ((bytearray, (10**9,)), "refusing bytearray"),
    ((_RECONSTRUCT, (np.ndarray, (4,), np.dtype("O"))), "object dtype"),
    ((str, (_SHARED,)), "refusing str() of list"),  # its text would be gigabytes
    ((list, (_SHARED,)), "4xN"),  # rows sharing one list: refused before numpy sees it
])
def test_pickles_build_nothing_larger_than_their_bytes(tmp_path, reduce, refused):
    src = tmp_path / "release"
    stream = io.BytesIO()
    _Crafted(stream, reduce).dump(_trial(0, 0, "", "left", "") | {"force": _MARK})
    bad = src / "bomb.pkl"
    src.mkdir()
    bad.write_bytes(stream.getvalue())
    assert bad.stat().st_size < 20_000
    dest = tmp_path / "raw"
    tracemalloc.start()
    try:
        with pytest.raises(RawDataError) as err:
            import_pickles(src, dest)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000  # numpy reports its allocations to tracemalloc: nothing the size the file names
    [problem] = err.value.problems
    assert problem.file == str(bad) and refused in problem.message, problem.message
    assert not dest.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["release"]


def test_real_arrays_fit_their_pickles_at_every_protocol(tmp_path):
    force = _force(50_000, 2.0)
    for protocol in (2, 3, 4, 5):
        path = _dump(tmp_path, f"p{protocol}.pkl", {"force": force}, protocol=protocol)
        np.testing.assert_array_equal(load_trial_pickle(path)["force"], force)


@pytest.mark.parametrize("key, value, found", [
    ("trial_number", 2.9, "found 2.9"), ("trial_number", True, "found True"), ("trial_number", -1, "found -1"),
    ("user_id", np.bool_(True), "found bool"), ("user_id", -3, "found -3"), ("user_id", 10**200, "found 1000"),
    ("user_id", 10**9, "found 1000000000"), ("trial_number", "3", "found '3'"),
    ("trial_number", float("nan"), "found nan"),
])
def test_user_ids_and_trial_numbers_must_be_small_non_negative_integers(tmp_path, release, key, value, found):
    bad = _dump(release, "bad.pkl", _trial(2, 0, "", "left", "") | {key: value})
    with pytest.raises(RawDataError) as err:
        import_pickles(release, tmp_path / "raw")
    [problem] = err.value.problems
    assert (problem.file, problem.column) == (str(bad), key)
    assert f"expected {key} as a non-negative integer below 1000000000, {found}" in problem.message
    assert not (tmp_path / "raw").exists()


def test_an_integral_float_trial_number_is_that_trial(tmp_path):
    _dump(tmp_path / "release", "a.pkl", _trial(3, 0, "", "left", "") | {"trial_number": 2.0, "user_id": 3.0})
    [folder] = import_pickles(tmp_path / "release", tmp_path / "raw")
    assert folder.name == "p03"
    assert pd.read_csv(folder / "trials.csv")["trial"].tolist() == [2]


def test_staging_is_outside_dest_and_a_failed_import_leaves_dest_unchanged(tmp_path, release, monkeypatch):
    dest = tmp_path / "raw"
    dest.mkdir()
    (dest / "README").write_text("mine\n")
    staged, original = [], pickle_import.validate_participant

    def validate(folder):
        staged.append(Path(folder))
        return original(folder) + [pickle_import.Problem(str(folder / "trials.csv"), 2, "phrase", "made up")]

    monkeypatch.setattr(pickle_import, "validate_participant", validate)
    with pytest.raises(RawDataError, match="made up"):
        import_pickles(release, dest)
    assert staged and all(dest not in folder.parents for folder in staged)
    assert staged[0].parent.parent == tmp_path  # on DEST's filesystem: beside it
    assert sorted(p.name for p in dest.iterdir()) == ["README"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw", "release"]
    monkeypatch.setattr(pickle_import, "validate_participant", original)
    assert import_pickles(release, dest) == [dest / "p00", dest / "p01"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw", "release"]


_ROW = [True] * 200_000  # one list, pickled once: every further reference to it is a 2-byte memo lookup
_X = [True] * 1000


@pytest.mark.parametrize("force", [
    pytest.param([[True] * 50_000 for _ in range(4)], id="list"),  # 1 byte per True in the file, 8 as float64
    pytest.param(tuple(tuple([True] * 50_000) for _ in range(4)), id="tuple"),
    pytest.param([_ROW] * 4, id="shared"),  # four rows, one memoized list
    pytest.param([[_X] * 1000] * 4, id="nested"),  # 4 million numbers named by a few kB
    pytest.param([np.zeros(25_000)] * 4, id="shared-array"),  # one array's bytes, four rows of it
    pytest.param(np.zeros((4, 50_000), dtype=np.int8), id="int8-array"),  # 1 byte per number, 8 as float64
])
def test_forces_of_python_containers_are_charged_before_conversion(tmp_path, force):
    bad = _dump(tmp_path / "release", "bomb.pkl", _trial(0, 0, "", "left", "") | {"force": force}, protocol=2)
    size = bad.stat().st_size
    tracemalloc.start()
    try:
        with pytest.raises(RawDataError) as err:
            import_pickles(tmp_path / "release", tmp_path / "raw")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    [problem] = err.value.problems
    assert (problem.file, problem.column) == (str(bad), "force")
    assert f"more than the {size}-byte pickle can hold" in problem.message, problem.message
    # What was built is the unpickled object itself (up to 8 bytes of references per byte of the file, twice for a
    # tuple while it is assembled), never the float64 array or the CSV text it would have become.
    assert peak < 20 * size + 1_000_000, (peak, size)
    assert not (tmp_path / "raw").exists()


def test_a_list_nested_in_itself_is_refused_after_a_bounded_walk(tmp_path):
    loop: list = []
    loop.append(loop)
    bad = _dump(tmp_path / "release", "loop.pkl", _trial(0, 0, "", "left", "") | {"force": [loop] * 4})
    with pytest.raises(RawDataError) as err:
        import_pickles(tmp_path / "release", tmp_path / "raw")
    [problem] = err.value.problems
    assert problem.file == str(bad) and "nested over 32 deep" in problem.message, problem.message


def test_forces_as_lists_of_floats_and_float32_arrays_import(tmp_path):
    force = _force(2000, 3.0)
    src = tmp_path / "release"
    _dump(src, "lists.pkl", _trial(0, 0, "", "left", "") | {"force": force.tolist()}, protocol=2)
    _dump(src, "tuples.pkl", _trial(0, 1, "", "up", "") | {"force": tuple(map(tuple, force.tolist()))})
    _dump(src, "float32.pkl", _trial(0, 2, "", "down", "") | {"force": force.astype(np.float32)}, protocol=2)
    [folder] = import_pickles(src, tmp_path / "raw")
    table, issues = load_raw(tmp_path / "raw")
    assert issues.empty and len(table) == 3
    np.testing.assert_array_equal(table.iloc[0]["fx"], force[1])


@pytest.mark.parametrize("kind", ["symlink", "fifo"])
def test_a_pickle_that_is_no_regular_file_is_refused_by_name_and_not_read(tmp_path, release, kind, no_blocking):
    target = _dump(tmp_path / "elsewhere", "secret.pkl", _trial(5, 0, "", "up", ""))
    bad = make_special(release / "5__0.pkl", kind, target=target)
    with pytest.raises(RawDataError) as err:
        import_pickles(release, tmp_path / "raw")
    [problem] = err.value.problems
    assert problem.file == str(bad)
    assert problem.message == f"{SPECIAL_KINDS[kind]}: expected a trial pickle, a regular file; it was not read"
    assert not (tmp_path / "raw").exists()


def test_an_error_quoting_the_stream_is_bounded(tmp_path):
    stream = io.BytesIO()
    _Crafted(stream, (float, ("7" * 50_000 + "x",))).dump(_trial(0, 0, "", "left", "") | {"force": _MARK})
    (tmp_path / "release").mkdir()
    (tmp_path / "release" / "long.pkl").write_bytes(stream.getvalue())
    with pytest.raises(RawDataError) as err:
        import_pickles(tmp_path / "release", tmp_path / "raw")
    [problem] = err.value.problems
    assert problem.message.startswith("not a loadable trial pickle: ") and "(50" in problem.message
    assert len(problem.message) < 320 and "7" * 201 not in problem.message

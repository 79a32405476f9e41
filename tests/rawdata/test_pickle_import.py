"""``import_pickles``: the authors' per-trial pickle release (SPEC §2) -> the raw layout, via a restricted unpickler.

The tests build such pickles themselves: both procedures, compound directions, empty adverbs, old and new pickle
protocols, and pickles that try to run code or load other classes (which must be refused without running)."""

from __future__ import annotations

import collections
import io
import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from forcelang.cli import app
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
    assert not dest.exists() or not any(dest.iterdir())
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
    assert list((tmp_path / "raw").iterdir()) == []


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

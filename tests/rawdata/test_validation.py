"""Validation (``forcelang.rawdata.validation``): in a participant folder every bad-input case names file, row and
column, all problems come in one pass, quoted, CRLF and BOM files read as text (real files under tmp_path); one
forces table, a raw forces.csv or a plain recording, checked on its own by ``validate_forces``."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
import pytest

from conftest import FORCES_HEADER, SPECIAL_KINDS, TRIALS_HEADER, make_special, valid_rows, write_participant
from forcelang.rawdata import (
    Problem, RawDataError, load_raw, read_forces, read_participant, validate_forces, validate_participant,
)

# valid_rows(3, 5): trials.csv lines 2-4 hold trials 0-2; forces.csv lines 2+5i .. 6+5i hold trial i's samples.


def _set(rows: list[list], index: int, column: int, value) -> None:
    rows[index][column] = value


def _case_write(folder: Path, mutate: Callable[[list, list], dict | None]) -> None:
    trials, forces = valid_rows(3, 5)
    kwargs = mutate(trials, forces) or {}
    write_participant(folder, kwargs.pop("trials", trials), kwargs.pop("forces", forces), **kwargs)


# (id, mutate(trials, forces) -> write_participant overrides, file, row, column, expected text)
ROW_CASES = [
    ("missing trials.csv", lambda t, f: {"trials": None}, "trials.csv", None, None, "missing file"),
    ("missing forces.csv", lambda t, f: {"forces": None}, "forces.csv", None, None, "missing file"),
    ("missing column", lambda t, f: {"trials": [r[:4] for r in t], "trials_header": TRIALS_HEADER[:4]},
     "trials.csv", 1, "direction", "missing column 'direction'"),
    ("extra column", lambda t, f: {"forces": [r + [1] for r in f], "forces_header": FORCES_HEADER + ("note",)},
     "forces.csv", 1, "note", "unexpected column 'note'"),
    ("misspelled column", lambda t, f: {"forces_header": ("procedure", "trial", "t", "fxx", "fy", "fz")},
     "forces.csv", 1, "fxx", "did you mean 'fx'"),
    ("non-numeric force", lambda t, f: _set(f, 7, 3, "abc"), "forces.csv", 9, "fx", "found 'abc'"),
    ("non-finite force", lambda t, f: _set(f, 2, 5, "inf"), "forces.csv", 4, "fz", "expected a finite number"),
    ("NaN force", lambda t, f: _set(f, 2, 4, "NaN"), "forces.csv", 4, "fy", "expected a finite number"),
    ("empty time", lambda t, f: _set(f, 11, 2, ""), "forces.csv", 13, "t", "found an empty cell"),
    ("time not increasing", lambda t, f: _set(f, 3, 2, f[2][2]), "forces.csv", 5, "t",
     "time not strictly increasing"),
    ("time going back", lambda t, f: _set(f, 8, 2, 0.0), "forces.csv", 10, "t", "row 9"),
    ("trial without samples", lambda t, f: {"forces": [r for r in f if r[1] != 2]}, "trials.csv", 4, None,
     "no samples"),
    ("samples without trial", lambda t, f: {"trials": [r for r in t if r[1] != 1]}, "forces.csv", 7, "trial",
     "samples without a trial"),
    ("duplicate trial id", lambda t, f: {"trials": t + [list(t[0])]}, "trials.csv", 5, "trial",
     "duplicate trial id"),
    ("non-integer trial id", lambda t, f: _set(t, 1, 1, "1.5"), "trials.csv", 3, "trial",
     "expected an integer trial id"),
    ("modifier outside MVV", lambda t, f: _set(t, 1, 3, "quikly"), "trials.csv", 3, "modifier",
     "did you mean 'quickly'"),
    ("direction outside MVV", lambda t, f: _set(t, 2, 4, "up-left"), "trials.csv", 4, "direction",
     "did you mean 'left-up'"),
    ("unknown procedure", lambda t, f: _set(t, 0, 0, "phrase2force"), "trials.csv", 2, "procedure",
     "did you mean 'phrase_to_force'"),
    ("too many fields", lambda t, f: {"forces": f[:4] + [f[4] + ["9"]] + f[5:]}, "forces.csv", 6, None,
     "expected 6 comma-separated fields"),
    ("too few fields", lambda t, f: {"trials": [t[0], t[1][:3], t[2]]}, "trials.csv", 3, None, "found 3"),
]


@pytest.mark.parametrize("mutate, file, row, column, expected",
                         [c[1:] for c in ROW_CASES], ids=[c[0] for c in ROW_CASES])
def test_each_bad_input_is_reported_with_file_and_row(tmp_path, mutate, file, row, column, expected):
    folder = tmp_path / "p03"
    _case_write(folder, mutate)
    problems = validate_participant(folder)
    matching = [p for p in problems if Path(p.file).name == file and p.row == row and p.column == column
                and expected in p.message]
    assert matching, "\n".join(map(str, problems))
    text = str(matching[0])
    assert text.startswith(str(folder / file))
    assert (f"row {row}" in text) == (row is not None)
    assert matching[0].participant == "p03"


def _bytes_file(name: str, data: bytes) -> Callable[[Path], None]:
    def write(folder: Path) -> None:
        write_participant(folder, *valid_rows(3, 5))
        (folder / name).write_bytes(data)
    return write


FILE_CASES = [
    ("xlsx renamed", _bytes_file("forces.csv", b"PK\x03\x04\x14\x00\x06\x00\x08\x00\x00\x00!\x00"), "forces.csv", 1,
     "not a CSV text file"),
    ("binary garbage", _bytes_file("trials.csv", b"procedure,trial\n\x00\x01\x02\xff\n"), "trials.csv", 2,
     "not a CSV text file"),
    ("not UTF-8", _bytes_file("trials.csv", b"procedure,trial,phrase,modifier,direction\n"
                                            b"phrase_to_force,0,caf\xe9,,left\n"), "trials.csv", 2, "not a UTF-8"),
    ("empty file", _bytes_file("forces.csv", b""), "forces.csv", None, "empty file"),
    ("header only trials", _bytes_file("trials.csv", b"procedure,trial,phrase,modifier,direction\n"), "trials.csv",
     None, "no trials"),
    ("unterminated quote", _bytes_file("trials.csv", b"procedure,trial,phrase,modifier,direction\n"
                                                     b'phrase_to_force,0,"move left,,left\nphrase_to_force,1,,,up\n'),
     "trials.csv", 2, "never closed"),
]


@pytest.mark.parametrize("write, file, row, expected", [c[1:] for c in FILE_CASES], ids=[c[0] for c in FILE_CASES])
def test_unreadable_files_are_reported(tmp_path, write, file, row, expected):
    folder = tmp_path / "p00"
    write(folder)
    problems = validate_participant(folder)
    assert any(Path(p.file).name == file and p.row == row and expected in p.message for p in problems), \
        "\n".join(map(str, problems))


def test_all_problems_of_a_folder_come_in_one_pass(tmp_path):
    trials, forces = valid_rows(4, 5)
    trials[1][3] = "quikly"
    trials[2][4] = "sideways"
    forces[3][3] = "abc"
    forces[12][2] = forces[11][2]
    forces = [r for r in forces if r[1] != 3]
    write_participant(tmp_path / "p01", trials, forces)
    problems = validate_participant(tmp_path / "p01")
    found = {(Path(p.file).name, p.row, p.column) for p in problems}
    assert found == {("trials.csv", 3, "modifier"), ("trials.csv", 4, "direction"), ("forces.csv", 5, "fx"),
                     ("forces.csv", 14, "t"), ("trials.csv", 5, None)}
    with pytest.raises(RawDataError) as err:
        load_raw(tmp_path, on_invalid="fail")
    assert len(err.value.problems) == 5
    assert str(err.value).splitlines()[0].startswith("5 problem")
    assert all(str(p) in str(err.value) for p in problems)


def test_many_bad_rows_of_one_trial_are_one_problem_listing_the_rows(tmp_path):
    trials, forces = valid_rows(2, 20)
    for row in forces[:20]:
        row[3] = "x"
    write_participant(tmp_path / "p00", trials, forces)
    [problem] = validate_participant(tmp_path / "p00")
    assert problem.row == 2 and problem.trial == 0
    assert "also rows 3, 4, 5, 6, 7, ..." in problem.message and "20 rows in all" in problem.message


def test_quoted_phrases_crlf_line_endings_and_byte_order_mark(tmp_path):
    folder = tmp_path / "p00"
    folder.mkdir()
    (folder / "trials.csv").write_bytes(b'\xef\xbb\xbfprocedure,trial,phrase,modifier,direction\r\n'
                                        b'phrase_to_force,0,"slowly, to the left",slowly,left\r\n'
                                        b'phrase_to_force,1,"a ""quoted""\r\nphrase",,lef\r\n')
    (folder / "forces.csv").write_bytes(b"\xef\xbb\xbfprocedure,trial,t,fx,fy,fz\r\n" + b"".join(
        f"phrase_to_force,{i},{t},1,2,3\r\n".encode() for i in (0, 1) for t in (0, 0.1)))
    table, problems = read_participant(folder)
    assert [(p.row, p.column) for p in problems] == [(3, "direction")]  # the record on lines 3-4
    assert table["phrase"].tolist() == ["slowly, to the left"]


def test_problem_text():
    problem = Problem("data/raw/p03/forces.csv", 118, "fx", "expected a finite number, found 'abc'")
    assert str(problem) == "data/raw/p03/forces.csv, row 118, column fx: expected a finite number, found 'abc'"
    assert str(Problem("data/raw/p03", None, None, "empty folder")) == "data/raw/p03: empty folder"


# ------------------------------------------------------------------------------------------- one forces table


def _forces_text(rows: list[list], header=FORCES_HEADER) -> str:
    return "\n".join(",".join(map(str, r)) for r in [list(header), *rows]) + "\n"


def test_a_good_forces_table_passes_and_reads_typed():
    _, forces = valid_rows(2, 4)
    assert validate_forces(_forces_text(forces), source="mine.csv") == []
    table, problems = read_forces(_forces_text(forces).encode(), source="mine.csv")
    assert problems == [] and list(table.columns) == list(FORCES_HEADER) and len(table) == 8
    assert table["trial"].dtype == np.int64 and table["fx"].dtype == np.float64
    np.testing.assert_allclose(table["fx"][4:], [-1.0, -1.5, -2.0, -2.5])


def test_a_bad_forces_row_names_file_row_column_and_what_was_expected():
    _, forces = valid_rows(2, 4)
    forces[2][3] = "abc"  # line 4
    forces[6][1] = "one"  # line 8
    problems = validate_forces(_forces_text(forces), source="mine.csv")
    assert [(p.file, p.row, p.column) for p in problems] == [("mine.csv", 4, "fx"), ("mine.csv", 8, "trial")]
    assert problems[0].message == "expected a finite number, found 'abc'"
    assert (problems[0].procedure, problems[0].trial) == ("phrase_to_force", 0)
    assert str(problems[1]) == "mine.csv, row 8, column trial: expected an integer trial id, found 'one'"
    assert problems[0].participant is None


def test_a_recording_is_checked_without_procedure_and_trial():
    text = "t,fx,fy,fz\n0.0,0,0,0\n0.1,1,0,0\n0.1,1,0,0\n0.2,1,2\n"
    problems = validate_forces(text, source="push.csv", layout="recording")
    assert [str(p) for p in problems] == [
        "push.csv, row 4, column t: time not strictly increasing: expected t > 0.1 (row 3), found 0.1",
        "push.csv, row 5: expected 4 comma-separated fields (t,fx,fy,fz), found 3",
    ]
    assert all(p.procedure is None and p.trial is None for p in problems)
    assert validate_forces(text, source="push.csv", layout="forces")[0].message.startswith("missing column")
    table, either = read_forces(text, source="push.csv", layout="either")
    assert either == problems and list(table.columns) == ["t", "fx", "fy", "fz"]
    with pytest.raises(ValueError, match="layout"):
        validate_forces(text, source="push.csv", layout="plain")


def test_a_data_frame_is_numbered_as_its_csv():
    frame = pd.DataFrame({"t": [0.0, 0.1, 0.2], "fx": [1.0, np.nan, 1.0], "fy": 0.0, "fz": 0.0})
    [problem] = validate_forces(frame, source="frame", layout="recording")
    assert (problem.row, problem.column) == (3, "fx") and "found an empty cell" in problem.message
    [header] = validate_forces(frame.rename(columns={"fz": "f_z"}), source="frame", layout="recording")
    assert (header.row, header.column, header.message) == (1, "f_z", "unexpected column 'f_z': did you mean 'fz'?")


def test_the_folder_validator_checks_forces_csv_with_the_same_validator(tmp_path):
    trials, forces = valid_rows(3, 5)
    forces[3][2] = forces[2][2]
    forces[9][5] = "inf"
    folder = write_participant(tmp_path / "p02", trials, forces)
    in_folder = [p for p in validate_participant(folder) if Path(p.file).name == "forces.csv"]
    alone = validate_forces((folder / "forces.csv").read_bytes(), source=folder / "forces.csv")
    assert len(alone) == 2 and in_folder == [replace(p, participant="p02") for p in alone]


# ------------------------------------------------------------------------------------------- plausibility checks


def _one_trial(folder: Path, t: list[float], fx: list[float]) -> Path:
    return write_participant(folder, [["phrase_to_force", 0, "", "", ""]],
                             [["phrase_to_force", 0, ti, fi, 0.5, 0.0] for ti, fi in zip(t, fx)])


@pytest.mark.parametrize("t, fx, row, column, expected", [
    ([4.0, 4.5], [1.0, 2.0], 2, "t", "expected t < T = 4 s (preprocess.duration)"),
    ([0.0, 10.0, 20.0, 30.0, 35.0], [1.0, 2.0, 1.0, 2.0, 1.0], 2, "t", "time looks like milliseconds"),  # steps
    ([0.0, 50.0], [1.0, 2.0], 2, "t", "time looks like milliseconds"),  # span > 10 T
    ([0.0, 0.01, 0.02], [1.0, 1e300, 2.0], 3, "fx", "implausible force: expected |fx| <= 1000 N"),
])
def test_implausible_trials_are_problems_with_file_row_and_column(tmp_path, t, fx, row, column, expected):
    folder = _one_trial(tmp_path / "p00", t, fx)
    [problem] = validate_participant(folder, duration=4.0, max_force=1000.0)
    assert (Path(problem.file).name, problem.row, problem.column, problem.trial) == ("forces.csv", row, column, 0)
    assert expected in problem.message
    with pytest.raises(RawDataError, match="problem"):
        load_raw(folder, duration=4.0, max_force=1000.0)


def test_a_trial_without_force_is_a_problem(tmp_path):
    folder = write_participant(tmp_path / "p00", [["phrase_to_force", 0, "", "", ""]],
                               [["phrase_to_force", 0, t, 0.0, 0.0, 0.0] for t in (0.0, 0.1)])
    [problem] = validate_participant(folder, duration=4.0, max_force=1000.0)
    assert "no force recorded" in problem.message and problem.row == 2


def test_the_bounds_come_from_the_arguments(tmp_path):
    folder = _one_trial(tmp_path / "p00", [2.0, 2.5], [1.0, 2.0])
    assert validate_participant(folder, duration=4.0, max_force=1000.0) == []
    assert "t < T = 2 s" in validate_participant(folder, duration=2.0, max_force=1000.0)[0].message
    assert "|fx| <= 1.5 N" in validate_participant(folder, duration=4.0, max_force=1.5)[0].message


@pytest.mark.parametrize("delimiter, name", [(";", "';'"), ("\t", "tab")])
def test_another_delimiter_is_named(tmp_path, delimiter, name):
    folder = write_participant(tmp_path / "p00", *valid_rows(2, 3))
    text = (folder / "forces.csv").read_text().replace(",", delimiter)
    (folder / "forces.csv").write_text(text)
    [problem] = validate_participant(folder)
    assert problem.message.startswith(f"forces.csv uses {name} as delimiter; expected ','")
    assert problem.row == 1


def test_skip_drops_the_implausible_trial_and_lists_it(tmp_path):
    trials, forces = valid_rows(3, 4)
    forces[5][3] = 5000.0  # trial 1
    write_participant(tmp_path / "raw" / "p00", trials, forces)
    table, issues = load_raw(tmp_path / "raw", on_invalid="skip", duration=4.0, max_force=1000.0)
    assert list(table["trial"]) == [0, 2]
    assert issues[["trial", "row", "column"]].values.tolist() == [[1, 7, "fx"]]
    assert "implausible force" in issues["problem"].iloc[0]


@pytest.mark.parametrize("kind", sorted(SPECIAL_KINDS))
def test_a_file_that_is_no_regular_file_is_named_for_what_it_is_and_not_read(tmp_path, kind, no_blocking):
    secret = tmp_path / "secret"
    secret.write_text("SECRET-LINE-4242\n")
    folder = write_participant(tmp_path / "raw" / "p00", *valid_rows(2, 3))
    forces = make_special(folder / "forces.csv", kind, target=secret)
    [problem] = validate_participant(folder)
    assert (problem.file, problem.row, problem.column) == (str(forces), None, None)
    assert problem.message == (f"{SPECIAL_KINDS[kind]}: expected a regular file of CSV text with columns "
                               "procedure,trial,t,fx,fy,fz; it was not read")  # not "missing file"
    with pytest.raises(RawDataError) as err:  # the ingest stage reads data/raw the same way
        load_raw(tmp_path / "raw")
    assert [p.message for p in err.value.problems] == [problem.message] and "SECRET" not in str(err.value)


def test_a_long_cell_is_quoted_as_a_bounded_escaped_excerpt(tmp_path):
    trials, forces = valid_rows(2, 3)
    trials[1][3] = "q" * 5000 + "\x07"
    folder = write_participant(tmp_path / "p00", trials, forces)
    [problem] = validate_participant(folder)
    assert problem.column == "modifier" and "found 'qqq" in problem.message
    assert "q" * 81 not in problem.message and "... (5001 characters)" in problem.message
    assert "\x07" not in problem.message and len(problem.message) < 250


def test_a_first_line_that_names_no_column_is_one_problem(tmp_path):
    folder = write_participant(tmp_path / "p00", *valid_rows(2, 3))
    text = (folder / "forces.csv").read_text()
    (folder / "forces.csv").write_text("root:x:0:0:root:/root:/bin/bash\n" + text.split("\n", 1)[1])
    [problem] = validate_participant(folder)
    assert (problem.row, problem.column) == (1, None)
    assert problem.message == ("not a header line: expected the columns procedure,trial,t,fx,fy,fz, found "
                               "'root:x:0:0:root:/root:/bin/bash'")

"""Raw-data validation and ingest: every bad-input case names file, row and column; skip drops only bad trials;
raw folders are never modified; the digitized real data ingests cleanly; ``forcelang validate`` and the ingest
stage behave as documented. All on real files under tmp_path."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from conftest import DIGITIZED, FORCES_HEADER, TRIALS_HEADER, valid_rows, write_participant
from forcelang.cli import app
from forcelang.rawdata import (
    ISSUE_COLUMNS,
    TABLE_COLUMNS,
    Problem,
    RawDataError,
    data_fingerprint,
    load_raw,
    participant_trial_hashes,
    read_participant,
    validate_participant,
    validate_path,
)

REPO = Path(__file__).resolve().parents[1]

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


def test_empty_folders_are_problems(tmp_path):
    (tmp_path / "root" / "p00").mkdir(parents=True)
    (tmp_path / "empty").mkdir()
    [root_problem] = validate_path(tmp_path / "root")
    assert "empty folder" in root_problem.message and root_problem.file == str(tmp_path / "root" / "p00")
    [empty] = validate_path(tmp_path / "empty")
    assert "empty folder" in empty.message
    [missing] = validate_path(tmp_path / "nowhere")
    assert "no such folder" in missing.message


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


def test_read_participant_gives_the_trials_layout(tmp_path):
    trials, forces = valid_rows(3, 4, procedure="force_to_phrase")
    trials.insert(0, ["phrase_to_force", 7, "", "", ""])
    forces += [["phrase_to_force", 7, t, 1.5, -2.0, 3.25] for t in (0.0, 0.5, 1.25)]
    write_participant(tmp_path / "p05", trials, forces)
    table, problems = read_participant(tmp_path / "p05")
    assert problems == []
    assert list(table.columns) == list(TABLE_COLUMNS)
    assert list(zip(table["procedure"], table["trial"])) == [("force_to_phrase", 0), ("force_to_phrase", 1),
                                                             ("force_to_phrase", 2), ("phrase_to_force", 7)]
    assert table["trial"].dtype == np.int64 and set(table["participant"]) == {"p05"}
    last = table.iloc[-1]
    assert (last["phrase"], last["modifier"], last["direction"]) == ("", "", "")
    np.testing.assert_array_equal(last["t"], [0.0, 0.5, 1.25])
    np.testing.assert_array_equal(last["fz"], [3.25, 3.25, 3.25])
    assert last["fx"].dtype == np.float64
    np.testing.assert_allclose(table.iloc[1]["fx"], [-1.0, -1.5, -2.0, -2.5])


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


def test_skip_drops_only_the_invalid_trials_and_reports_them(tmp_path):
    raw = tmp_path / "raw"
    write_participant(raw / "p00", *valid_rows(3, 5))
    trials, forces = valid_rows(3, 5)
    forces[7][3] = "abc"  # trial 1
    write_participant(raw / "p01", trials, forces)
    write_participant(raw / "p02", *valid_rows(3, 5)[:1], None)  # no forces.csv: the whole participant goes
    table, issues = load_raw(raw, on_invalid="skip")
    assert list(zip(table["participant"], table["trial"])) == [("p00", 0), ("p00", 1), ("p00", 2), ("p01", 0),
                                                               ("p01", 2)]
    assert list(issues.columns) == list(ISSUE_COLUMNS)
    rows = issues.astype(object).where(issues.notna(), None).to_dict("records")
    assert [(r["participant"], r["trial"], Path(r["file"]).name, r["row"], r["column"]) for r in rows] == [
        ("p01", 1, "forces.csv", 9, "fx"), ("p02", None, "forces.csv", None, None), ("p02", None, "p02", None, None)]
    assert "participant skipped" in rows[-1]["problem"]
    with pytest.raises(RawDataError, match="2 problem"):
        load_raw(raw)


def test_skip_with_nothing_valid_left_raises(tmp_path):
    write_participant(tmp_path / "p00", *valid_rows(1, 3)[:1], None)
    with pytest.raises(RawDataError, match="no valid trial"):
        load_raw(tmp_path, on_invalid="skip")
    with pytest.raises(ValueError, match="on_invalid"):
        load_raw(tmp_path, on_invalid="ignore")


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()} | {"dirs": str(sorted(map(str, root.rglob("*"))))}


def test_raw_folders_are_not_modified(tmp_path):
    raw = tmp_path / "raw"
    write_participant(raw / "p00", *valid_rows(3, 5))
    trials, forces = valid_rows(3, 5)
    trials[0][4] = "west"
    write_participant(raw / "p01", trials, forces)
    before = _tree_digest(raw)
    validate_path(raw)
    load_raw(raw, on_invalid="skip")
    with pytest.raises(RawDataError):
        load_raw(raw)
    data_fingerprint(raw)
    participant_trial_hashes(raw / "p00")
    assert _tree_digest(raw) == before


def test_fingerprint_and_trial_hashes(tmp_path):
    raw = tmp_path / "raw"
    write_participant(raw / "p00", *valid_rows(3, 5))
    write_participant(raw / "p01", *valid_rows(2, 5, procedure="force_to_phrase"))
    first = data_fingerprint(raw)
    assert first["participants"] == ["p00", "p01"] and len(first["sha256"]) == 64
    assert data_fingerprint(raw) == first
    shutil.copytree(raw / "p00", tmp_path / "copy" / "p17")
    assert participant_trial_hashes(tmp_path / "copy" / "p17") == participant_trial_hashes(raw / "p00")
    assert len(participant_trial_hashes(raw / "p00")) == 3
    forces = raw / "p00" / "forces.csv"
    forces.write_text(forces.read_text().replace("-0.5,", "-0.25,", 1))
    assert data_fingerprint(raw)["sha256"] != first["sha256"]
    assert participant_trial_hashes(raw / "p00") != participant_trial_hashes(tmp_path / "copy" / "p17")


# ----------------------------------------------------------------------------------------------- digitized data

DIGITIZED_COUNTS = {  # the table of the digitized data's README
    "p00": (42, 42), "p01": (42, 33), "p02": (42, 35), "p03": (42, 42),
    "p04": (42, 42), "p05": (42, 42), "p06": (42, 42), "p07": (42, 40),
}


@pytest.mark.skipif(not DIGITIZED.is_dir(), reason="digitized data not present beside the repository")
def test_digitized_data_ingests_with_zero_problems_and_the_readme_counts():
    table, issues = load_raw(DIGITIZED)
    assert issues.empty
    counts = table.groupby(["participant", "procedure"]).size().unstack()
    assert {p: (counts.at[p, "phrase_to_force"], counts.at[p, "force_to_phrase"]) for p in counts.index} \
        == DIGITIZED_COUNTS
    assert (table["procedure"] == "phrase_to_force").sum() == 336
    assert (table["procedure"] == "force_to_phrase").sum() == 318
    assert table["t"].map(len).sum() == sum(len(open(f).readlines()) - 1 for f in DIGITIZED.glob("p*/forces.csv"))
    assert table.iloc[0]["t"][0] == 0.0 and float(table["t"].map(lambda t: t[-1]).max()) > 6.0


# ------------------------------------------------------------------------------------------------ command line


def test_validate_command(tmp_path):
    runner = CliRunner()
    good = write_participant(tmp_path / "good" / "p00", *valid_rows(2, 4))
    result = runner.invoke(app, ["validate", str(good.parent)])
    assert result.exit_code == 0, result.output
    assert "OK" in result.output
    trials, forces = valid_rows(2, 4)
    forces[1][2] = "abc"
    trials[1][3] = "greatley"
    write_participant(tmp_path / "bad" / "p00", trials, forces)
    result = runner.invoke(app, ["validate", str(tmp_path / "bad" / "p00")])
    assert result.exit_code == 1
    assert f"{tmp_path / 'bad' / 'p00' / 'forces.csv'}, row 3, column t: expected a finite number" in result.output
    assert "row 3, column modifier" in result.output and "did you mean 'greatly'" in result.output
    assert "2 problem(s)" in result.output


# ----------------------------------------------------------------------------------------------- ingest stage


def _run_ingest(workdir: Path, raw: Path, on_invalid: str) -> subprocess.CompletedProcess:
    params = {"data": {"raw_dir": str(raw), "procedures": ["phrase_to_force"], "on_invalid": on_invalid},
              "tracking": {"enabled": False}}
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "params.yaml").write_text(yaml.safe_dump(params))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "stages.ingest"], cwd=workdir, env=env, capture_output=True,
                          text=True, timeout=120)


def test_ingest_stage_writes_table_and_issues(tmp_path):
    raw = tmp_path / "raw"
    write_participant(raw / "p00", *valid_rows(3, 5))
    write_participant(raw / "p01", *valid_rows(2, 5))
    done = _run_ingest(tmp_path / "work", raw, "fail")
    assert done.returncode == 0, done.stderr
    table = pd.read_parquet(tmp_path / "work" / "data" / "interim" / "trials.parquet")
    assert len(table) == 5 and list(table.columns) == list(TABLE_COLUMNS)
    np.testing.assert_allclose(table.iloc[0]["t"], [0.0, 0.01, 0.02, 0.03, 0.04])
    issues = (tmp_path / "work" / "reports" / "ingest_issues.csv").read_text()
    assert issues.strip() == ",".join(ISSUE_COLUMNS)


def test_ingest_stage_fails_on_bad_data_without_writing_a_table(tmp_path):
    raw = tmp_path / "raw"
    trials, forces = valid_rows(3, 5)
    trials[2][4] = "lefft"
    forces[0][2] = "nan"
    write_participant(raw / "p00", trials, forces)
    before = _tree_digest(raw)
    done = _run_ingest(tmp_path / "work", raw, "fail")
    assert done.returncode == 1
    assert "trials.csv, row 4, column direction" in done.stderr and "forces.csv, row 2, column t" in done.stderr
    assert not (tmp_path / "work" / "data" / "interim" / "trials.parquet").exists()
    issues = pd.read_csv(tmp_path / "work" / "reports" / "ingest_issues.csv")
    assert len(issues) == 2
    done = _run_ingest(tmp_path / "work", raw, "skip")
    assert done.returncode == 0, done.stderr
    table = pd.read_parquet(tmp_path / "work" / "data" / "interim" / "trials.parquet")
    assert table["trial"].tolist() == [1]
    assert sorted(pd.read_csv(tmp_path / "work" / "reports" / "ingest_issues.csv")["trial"]) == [0, 2]
    assert _tree_digest(raw) == before


def test_problem_text():
    problem = Problem("data/raw/p03/forces.csv", 118, "fx", "expected a finite number, found 'abc'")
    assert str(problem) == "data/raw/p03/forces.csv, row 118, column fx: expected a finite number, found 'abc'"
    assert str(Problem("data/raw/p03", None, None, "empty folder")) == "data/raw/p03: empty folder"

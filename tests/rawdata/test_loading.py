"""Loading raw roots (``forcelang.rawdata.loading``): the trials layout; skip drops only bad trials; raw folders are
never modified; the digitized real data ingests cleanly; ``forcelang validate`` behaves as documented (the ingest
stage: ``tests/stages/test_ingest_stage.py``). All on real files under tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import tree_digest, valid_rows, write_participant
from forcelang.cli import app
from forcelang.rawdata import (
    ISSUE_COLUMNS,
    TABLE_COLUMNS,
    RawDataError,
    data_fingerprint,
    load_raw,
    participant_trial_hashes,
    read_participant,
    validate_path,
)

REPO = Path(__file__).resolve().parents[2]


def test_empty_folders_are_problems(tmp_path):
    (tmp_path / "root" / "p00").mkdir(parents=True)
    (tmp_path / "empty").mkdir()
    [root_problem] = validate_path(tmp_path / "root")
    assert "empty folder" in root_problem.message and root_problem.file == str(tmp_path / "root" / "p00")
    [empty] = validate_path(tmp_path / "empty")
    assert "empty folder" in empty.message
    [missing] = validate_path(tmp_path / "nowhere")
    assert "no such folder" in missing.message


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


def test_raw_folders_are_not_modified(tmp_path):
    raw = tmp_path / "raw"
    write_participant(raw / "p00", *valid_rows(3, 5))
    trials, forces = valid_rows(3, 5)
    trials[0][4] = "west"
    write_participant(raw / "p01", trials, forces)
    before = tree_digest(raw)
    validate_path(raw)
    load_raw(raw, on_invalid="skip")
    with pytest.raises(RawDataError):
        load_raw(raw)
    data_fingerprint(raw)
    participant_trial_hashes(raw / "p00")
    assert tree_digest(raw) == before


# ----------------------------------------------------------------------------------------------- digitized data

DIGITIZED_COUNTS = {  # the table of data/raw/README.md
    "p00": (42, 42), "p01": (42, 33), "p02": (42, 35), "p03": (42, 42),
    "p04": (42, 42), "p05": (42, 42), "p06": (42, 42), "p07": (42, 40),
}


def test_digitized_data_ingests_with_zero_problems_and_the_readme_counts(digitized):
    table, issues = load_raw(digitized)
    assert issues.empty
    counts = table.groupby(["participant", "procedure"]).size().unstack()
    assert {p: (counts.at[p, "phrase_to_force"], counts.at[p, "force_to_phrase"]) for p in counts.index} \
        == DIGITIZED_COUNTS
    assert (table["procedure"] == "phrase_to_force").sum() == 336
    assert (table["procedure"] == "force_to_phrase").sum() == 318
    assert table["t"].map(len).sum() == sum(len(open(f).readlines()) - 1 for f in digitized.glob("p*/forces.csv"))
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

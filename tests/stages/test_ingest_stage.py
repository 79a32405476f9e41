"""Stage ``ingest`` (``stages/ingest.py``): the trial table and the issues file, or a stop that writes no table."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from conftest import REPO, repo_params, tree_digest, valid_rows, write_participant
from forcelang.rawdata import ISSUE_COLUMNS, TABLE_COLUMNS



def _run_ingest(workdir: Path, raw: Path, on_invalid: str) -> subprocess.CompletedProcess:
    params = repo_params()
    params["data"].update(raw_dir=str(raw), on_invalid=on_invalid)
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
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
    before = tree_digest(raw)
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
    assert tree_digest(raw) == before


def test_ingest_stage_stops_on_a_file_that_differs_from_the_manifest_and_names_it(tmp_path):
    import hashlib

    raw = tmp_path / "raw"
    write_participant(raw / "p00", *valid_rows(3, 5))
    files = sorted(raw.rglob("*.csv"))
    (raw / "SHA256SUMS").write_text("".join(f"{hashlib.sha256(f.read_bytes()).hexdigest()}  "
                                            f"{f.relative_to(raw).as_posix()}\n" for f in files))
    assert _run_ingest(tmp_path / "work", raw, "fail").returncode == 0
    forces = raw / "p00" / "forces.csv"
    forces.write_text(forces.read_text().replace("-0.5", "-5.0", 1))
    done = _run_ingest(tmp_path / "work", raw, "skip")
    assert done.returncode == 1
    named = [line for line in done.stderr.splitlines() if str(forces) in line]
    assert len(named) == 1 and "edited or damaged" in named[0]
    assert "on_invalid" not in done.stderr  # skip would not get past it, so it is not suggested

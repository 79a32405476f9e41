"""``forcelang add-participant``: a valid folder (or one user's pickles) is copied in; every kind of invalid one is
refused with all its problems and leaves the raw folder byte-identical; afterwards ``dvc status`` reruns ingest."""

from __future__ import annotations

import hashlib
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import copy_project, repo_params
from forcelang.cli import app
from forcelang.participants import add_participant, next_free_id
from forcelang.rawdata import RawDataError
from forcelang.simulate import simulate_study

BIN = Path(sys.executable).parent


def tree_hash(folder: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0")
        if path.is_file():
            digest.update(path.read_bytes())
    return digest.hexdigest()


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    simulate_study(tmp_path / "lab" / "raw", participants=2, seed=0)
    return tmp_path / "lab" / "raw"


@pytest.fixture
def src(tmp_path: Path) -> Path:
    return simulate_study(tmp_path / "src", participants=1, seed=5)[0]


def test_adds_a_valid_folder_under_the_next_free_id(raw, src):
    added = add_participant(src, raw)
    assert added.participant == "p02" and added.folder == raw / "p02" and added.trials == 84
    for name in ("trials.csv", "forces.csv"):
        assert (raw / "p02" / name).read_bytes() == (src / name).read_bytes()
    assert sorted(p.name for p in raw.parent.iterdir()) == ["raw"]  # the staging folder is gone
    assert next_free_id(raw) == "p03"


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text(encoding="utf-8")
    assert old in text
    path.write_text(text.replace(old, new, 1), encoding="utf-8")


def _bad_column(src: Path, raw: Path) -> tuple[Path, str | None]:
    _edit(src / "forces.csv", "procedure,trial,t,fx,fy,fz", "procedure,trial,t,fq,fy,fz")
    return src, None


def _bad_word(src: Path, raw: Path) -> tuple[Path, str | None]:
    _edit(src / "trials.csv", ",quickly,", ",quikly,")
    return src, None


def _duplicate(src: Path, raw: Path) -> tuple[Path, str | None]:
    copy = src.parent / "renamed"
    shutil.copytree(raw / "p01", copy)
    return copy, None


def _existing_id(src: Path, raw: Path) -> tuple[Path, str | None]:
    return src, "p01"


def _empty(src: Path, raw: Path) -> tuple[Path, str | None]:
    empty = src.parent / "empty"
    empty.mkdir()
    return empty, None


@pytest.mark.parametrize("make, expected", [
    (_bad_column, "forces.csv, row 1, column fq: unexpected column 'fq': did you mean 'fx'?"),
    (_bad_word, "column modifier: expected an MVV modifier or empty, found 'quikly'; did you mean 'quickly'?"),
    (_duplicate, "duplicates participant 'p01': 84 of its 84 valid trials"),
    (_existing_id, "participant 'p01' exists"),
    (_empty, "empty folder"),
])
def test_refuses_invalid_folders_without_touching_the_raw_folder(raw, src, make, expected):
    folder, participant_id = make(src, raw)
    before, siblings = tree_hash(raw), sorted(raw.parent.iterdir())
    with pytest.raises(RawDataError) as err:
        add_participant(folder, raw, participant_id=participant_id)
    assert expected in str(err.value)
    assert "nothing was copied" in str(err.value)
    assert tree_hash(raw) == before and sorted(raw.parent.iterdir()) == siblings


def test_cli_reports_every_problem_together_and_exits_1(raw, src):
    _bad_column(src, raw)
    _bad_word(src, raw)
    before = tree_hash(raw)
    result = CliRunner().invoke(app, ["add-participant", str(src), "--raw-dir", str(raw), "--id", "p00"])
    assert result.exit_code == 1
    assert "unexpected column 'fq'" in result.output and "'quikly'" in result.output
    assert "participant 'p00' exists" in result.output
    assert tree_hash(raw) == before


def _pickle_user(folder: Path, user: int, trials: int = 2) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for number in range(trials):
        t = np.linspace(0.0, 2.0, 40)
        force = np.stack([t, -3.0 * np.sin(np.pi * t / 2) * (user + 1), 0.1 * t, 0.0 * t])
        trial = {"user_id": user, "trial_number": number, "force": force, "adverb": "slowly",
                 "first_cartesian_direction": "left", "second_cartesian_direction": None}
        (folder / f"{user}__{number}.pkl").write_bytes(pickle.dumps(trial))


def test_adds_one_users_pickles_and_refuses_several(raw, tmp_path):
    _pickle_user(tmp_path / "one", 3)
    added = add_participant(tmp_path / "one", raw, participant_id="lab11")
    assert added.trials == 2 and (raw / "lab11" / "forces.csv").is_file()
    _pickle_user(tmp_path / "two", 4)
    _pickle_user(tmp_path / "two", 5)
    before = tree_hash(raw)
    with pytest.raises(RawDataError, match="pickles of 2 users"):
        add_participant(tmp_path / "two", raw)
    assert tree_hash(raw) == before


@pytest.mark.slow
def test_dvc_status_shows_ingest_changed_after_adding(tmp_path, src):
    repo = copy_project(tmp_path / "repo", params=repo_params())  # tracking off: MLflow stays out of this test
    simulate_study(repo / "data" / "raw", participants=2, seed=0)
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "FORCELANG_QUIET": "1"}

    def dvc(*args: str) -> str:
        done = subprocess.run([str(BIN / "dvc"), *args], cwd=repo, env=env, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, f"dvc {' '.join(args)}:\n{done.stdout}\n{done.stderr}"
        return done.stdout

    dvc("repro", "ingest")
    assert "ingest" not in dvc("status", "ingest")
    cwd = Path.cwd()
    os.chdir(repo)  # add-participant reads params.yaml and runs dvc status from the project root
    try:
        result = CliRunner().invoke(app, ["add-participant", str(src)], env=env)
    finally:
        os.chdir(cwd)
    assert result.exit_code == 0, result.output
    assert "added participant p02" in result.output
    assert "  ingest: changed deps: data/raw (modified)" in result.output
    status = dvc("status", "ingest")
    assert "ingest:" in status and "changed deps" in status and "data/raw" in status

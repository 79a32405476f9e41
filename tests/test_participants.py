"""``forcelang add-participant``: a valid folder (or one user's pickles) is copied in; every kind of invalid one is
refused with all its problems and leaves the raw folder byte-identical; what lands is the copy that was validated;
concurrent runs are serialized (the second sees the first's participant); a run killed mid-copy leaves the raw folder
without the participant and the next run removes its staging folder; afterwards ``dvc status`` reruns ingest, and a
staging folder left inside the raw folder does not."""

from __future__ import annotations

import hashlib
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import REPO, SPECIAL_KINDS, copy_project, make_special, repo_params
from forcelang.cli import app
from forcelang import participants
from forcelang.participants import ParticipantConflict, add_participant, next_free_id
from forcelang.rawdata import RawDataError, participant_folders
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
    assert sorted(p.name for p in raw.parent.iterdir()) == ["raw"]  # nothing beside the raw folder
    assert sorted(p.name for p in raw.iterdir()) == ["p00", "p01", "p02"]  # no staging folder, no lock file left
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


def test_cli_gives_each_problem_its_own_error_line(raw, src):
    """Two distinct problems (a misspelt column, a misspelt modifier): two ``error:`` lines, then their count."""
    _bad_column(src, raw)
    _bad_word(src, raw)
    before, siblings = tree_hash(raw), sorted(raw.parent.iterdir())
    result = CliRunner().invoke(app, ["add-participant", str(src), "--raw-dir", str(raw)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    *errors, count = result.stderr.splitlines()
    assert len(errors) == 2 and all(line.startswith(f"error: {src}{os.sep}") for line in errors), errors
    assert {("unexpected column 'fq'" in line, "found 'quikly'" in line) for line in errors} == {(True, False),
                                                                                                 (False, True)}
    assert count == f"2 problem(s) in {src}; nothing was copied to {raw}"
    assert result.stdout == ""
    assert tree_hash(raw) == before and sorted(raw.parent.iterdir()) == siblings


def test_cli_without_params_yaml_or_raw_dir_is_an_error_line(src, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["add-participant", str(src)])
    assert result.exit_code == 2
    assert result.stderr.splitlines() == [f"error: no params.yaml in {tmp_path}: run in the project root or pass "
                                          "--raw-dir"]


def test_validates_the_staged_copy_so_a_file_changed_during_the_copy_is_refused(raw, src, monkeypatch):
    copy_into = participants._copy_into

    def copy_then_change(folder: Path, staging: Path) -> None:  # the source changing while it is read
        copy_into(folder, staging)
        _edit(staging / "forces.csv", "procedure,trial,t,fx,fy,fz", "procedure,trial,t,fq,fy,fz")

    monkeypatch.setattr(participants, "_copy_into", copy_then_change)
    before = tree_hash(raw)
    with pytest.raises(RawDataError) as err:
        add_participant(src, raw, participant_id="p07")
    assert f"{src / 'forces.csv'}, row 1, column fq: unexpected column 'fq'" in str(err.value)  # named as the source
    assert tree_hash(raw) == before and sorted(p.name for p in raw.iterdir()) == ["p00", "p01"]


def test_stages_inside_the_raw_folder_and_renames_on_its_filesystem(raw, src, monkeypatch):
    # A tmpfs mount needs root, which the test suite does not assume: the rename staying inside the raw folder (one
    # directory, one st_dev) is what makes it work on a mount point.
    renames = []
    rename = os.rename

    def spy(old, new):
        renames.append((Path(old), Path(new), os.stat(old).st_dev, sorted(os.listdir(old))))
        rename(old, new)

    monkeypatch.setattr(os, "rename", spy)
    add_participant(src, raw, participant_id="p07")
    [(old, new, device, files)] = renames
    assert old.parent == raw and old.name.startswith(".staging-p07-") and new == raw / "p07"
    assert device == os.stat(raw).st_dev and files == ["forces.csv", "trials.csv"]
    assert participant_folders(raw) == [raw / "p00", raw / "p01", raw / "p07"]


def _cli(*args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "FORCELANG_QUIET": "1"}
    return subprocess.Popen([sys.executable, "-c", "from forcelang.cli import app; app()", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("ids, refusals", [
    (("p07", "p08"), ["duplicates participant '{winner}': 84 of its 84 valid trials are identical"]),
    (("p07", "p07"), ["participant 'p07' exists in", "duplicates participant '{winner}': 84 of its 84"]),
])
def test_concurrent_runs_one_succeeds_the_other_is_refused_a_line_per_conflict(raw, src, tmp_path, ids, refusals):
    runs = [_cli("add-participant", str(src), "--raw-dir", str(raw), "--id", i, cwd=tmp_path) for i in ids]
    done = [(run.wait(timeout=120), *run.communicate()) for run in runs]
    assert sorted(rc for rc, _, _ in done) == [0, 1], done
    (_, won, _), = [d for d in done if d[0] == 0]
    (_, _, lost), = [d for d in done if d[0] == 1]
    winner = won.split()[2].rstrip(":")  # "added participant p07: 84 trials ..."
    lines = lost.strip().splitlines()
    errors = lines if len(refusals) == 1 else lines[:-1]  # several conflicts: their count last
    assert len(errors) == len(refusals) and all(line.startswith("error: ") for line in errors), lost
    assert all(r.format(winner=winner) in line for r, line in zip(refusals, errors)), lost
    assert "nothing was copied" in lines[-1], lost
    assert sorted(p.name for p in raw.iterdir()) == ["p00", "p01", winner]
    assert all((raw / winner / n).read_bytes() == (src / n).read_bytes() for n in ("trials.csv", "forces.csv"))


def test_conflict_alone_is_one_line(raw, src):
    with pytest.raises(ParticipantConflict) as err:
        add_participant(raw / "p01", raw, participant_id="p01")
    assert str(err.value).count("\n") == 0
    assert "participant 'p01' exists" in str(err.value) and "duplicates participant 'p01'" in str(err.value)


def _big_participant(src: Path, dest: Path, copies: int = 20) -> Path:
    """``src``'s trials ``copies`` times over (renumbered): a valid folder that takes about a second to validate."""
    dest.mkdir()
    for name in ("trials.csv", "forces.csv"):
        table = pd.read_csv(src / name, keep_default_na=False, dtype={"trial": np.int64})
        pd.concat([table.assign(trial=table["trial"] + 1000 * k) for k in range(copies)]).to_csv(dest / name,
                                                                                               index=False)
    return dest


def test_a_run_killed_mid_copy_leaves_no_participant_and_the_next_run_cleans_up(raw, src, tmp_path):
    big = _big_participant(src, tmp_path / "big")
    run = _cli("add-participant", str(big), "--raw-dir", str(raw), "--id", "p07", cwd=tmp_path)
    deadline = time.monotonic() + 60
    while not list(raw.glob(".staging-*")) and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    run.send_signal(signal.SIGKILL)  # while it copies or validates the staged copy
    run.wait(timeout=30)
    leftover = sorted(p.name for p in raw.iterdir())
    assert run.returncode == -signal.SIGKILL, run.communicate()
    assert leftover[:2] == [".add-participant.lock", ".staging-p07-" + str(run.pid)] and leftover[2:] == ["p00", "p01"]
    assert participant_folders(raw) == [raw / "p00", raw / "p01"]  # ingest does not see the leftover
    added = add_participant(src, raw)
    assert added.participant == "p02"
    assert sorted(p.name for p in raw.iterdir()) == ["p00", "p01", "p02"]  # the leftover and the lock are gone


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
    leftover = repo / "data" / "raw" / ".staging-p02-99999"  # what a killed add-participant leaves
    shutil.copytree(src, leftover)
    (repo / "data" / "raw" / ".add-participant.lock").touch()
    assert "ingest" not in dvc("status", "ingest")  # .dvcignore: the dependency hash of data/raw is unchanged
    cwd = Path.cwd()
    os.chdir(repo)  # add-participant reads params.yaml and runs dvc status from the project root
    try:
        result = CliRunner().invoke(app, ["add-participant", str(src)], env=env)
    finally:
        os.chdir(cwd)
    assert result.exit_code == 0, result.output
    assert "added participant p02" in result.output
    assert sorted(p.name for p in (repo / "data" / "raw").iterdir()) == ["p00", "p01", "p02"]  # leftover removed
    assert "  ingest: changed deps: data/raw (modified)" in result.output
    status = dvc("status", "ingest")
    assert "ingest:" in status and "changed deps" in status and "data/raw" in status


SECRET = "root:$6$SECRET-SALT-4242$hashhashhash:19700:0:99999:7:::"


@pytest.fixture
def secret(tmp_path: Path) -> Path:
    """A file like the system's shadow password file, with a line that must never be printed."""
    path = tmp_path / "shadow"
    path.write_text(SECRET + "\ndaemon:*:19700:0:99999:7:::\n")
    return path


@pytest.mark.parametrize("name, kind", [
    ("forces.csv", "symlink"), ("trials.csv", "symlink"), ("forces.csv", "fifo"), ("forces.csv", "device"),
])
def test_a_file_that_is_no_regular_file_is_refused_by_name_unread_and_unstaged(raw, src, secret, monkeypatch,
                                                                               no_blocking, name, kind):
    make_special(src / name, kind, target=secret)
    copies = []
    monkeypatch.setattr(participants, "_copy_into", lambda *args: copies.append(args))
    before = tree_hash(raw)
    result = CliRunner().invoke(app, ["add-participant", str(src), "--raw-dir", str(raw)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "SECRET" not in result.output and "daemon" not in result.output
    [line] = result.stderr.splitlines()  # the other file is valid: one problem, its own line
    assert line == (f"error: {src / name}: {SPECIAL_KINDS[kind]}: expected a regular file of CSV text with columns "
                    f"{'procedure,trial,t,fx,fy,fz' if name == 'forces.csv' else 'procedure,trial,phrase,modifier,direction'}"
                    f"; it was not read; nothing was copied to {raw}")
    assert copies == [] and not list(raw.glob(".staging-*"))  # refused before anything was staged
    assert tree_hash(raw) == before


def test_a_file_swapped_for_a_link_after_the_check_is_not_copied(raw, src, secret, monkeypatch):
    check = participants.special_file_problems

    def check_then_swap(folder):  # the source changing between the check and the copy
        found = check(folder)
        make_special(src / "forces.csv", "symlink", target=secret)
        return found

    monkeypatch.setattr(participants, "special_file_problems", check_then_swap)
    staged = []
    read = participants.read_participant
    monkeypatch.setattr(participants, "read_participant", lambda folder: staged.append(folder) or read(folder))
    with pytest.raises(RawDataError) as err:
        add_participant(src, raw)
    assert f"{src / 'forces.csv'}: is a symbolic link" in str(err.value) and "SECRET" not in str(err.value)
    assert staged == [] and not list(raw.glob(".staging-*"))


def test_a_line_that_is_no_header_is_quoted_once_and_bounded(raw, src):
    forces = src / "forces.csv"
    forces.write_text("z" * 10_000 + "\x1b[2J\n" + forces.read_text().split("\n", 1)[1])
    result = CliRunner().invoke(app, ["add-participant", str(src), "--raw-dir", str(raw)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    [line] = result.stderr.splitlines()
    assert line.startswith(f"error: {forces}, row 1: not a header line: expected the columns "
                           "procedure,trial,t,fx,fy,fz, found 'zzz")
    assert "z" * 81 not in line and "\x1b" not in line and "(10004 characters)" in line
    assert len(line) < len(f"{forces}{raw}") + 250  # the paths, the message and 80 characters of the line

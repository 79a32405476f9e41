"""The SHA-256 manifest of a raw root (``forcelang.rawdata.manifest``): the shipped data matches its SHA256SUMS;
an edited, cut or removed file stops ingest before any data is read, named in one line; unlisted files are read."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from conftest import DIGITIZED, make_special, tree_digest, valid_rows, write_participant
from forcelang.rawdata import MANIFEST, RawDataError, check_manifest, dataset_name, load_raw, validate_path
from forcelang.rawdata.manifest import manifest_status, read_manifest


def _with_manifest(raw: Path) -> Path:
    lines = [f"{hashlib.sha256(f.read_bytes()).hexdigest()}  {f.relative_to(raw).as_posix()}"
             for f in sorted(raw.rglob("*.csv"))]
    (raw / MANIFEST).write_text("\n".join(lines) + "\n")
    return raw


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    for name, n in (("p00", 3), ("p01", 2)):
        write_participant(tmp_path / "raw" / name, *valid_rows(n, 5))
    return _with_manifest(tmp_path / "raw")


def test_the_shipped_data_matches_its_manifest_and_the_manifest_lists_every_csv():
    entries, problems = read_manifest(DIGITIZED)
    assert problems == [] and check_manifest(DIGITIZED) == []
    assert sorted(entries) == sorted(f.relative_to(DIGITIZED).as_posix() for f in DIGITIZED.glob("p*/*.csv"))
    assert len(entries) == 16 and manifest_status(DIGITIZED) == "16 files match SHA256SUMS"


def test_an_edited_file_stops_load_raw_with_one_line_naming_it_whatever_on_invalid(raw):
    forces = raw / "p01" / "forces.csv"
    forces.write_bytes(forces.read_bytes().replace(b"-0.5", b"-0.6", 1))
    before = tree_digest(raw)
    for on_invalid in ("fail", "skip"):
        with pytest.raises(RawDataError) as caught:
            load_raw(raw, on_invalid=on_invalid)
        [problem] = caught.value.problems
        assert problem.file == str(forces) and "edited or damaged" in problem.message
        assert not caught.value.skippable
        lines = str(caught.value).splitlines()
        assert len(lines) == 2 and str(forces) in lines[1] and "SHA256SUMS" in lines[0]
    assert tree_digest(raw) == before  # the check reads, and changes nothing


def test_a_truncated_and_a_removed_file_are_each_named(raw):
    trials = raw / "p00" / "trials.csv"
    trials.write_bytes(trials.read_bytes()[:20])
    (raw / "p01" / "forces.csv").unlink()
    problems = check_manifest(raw)
    assert [(Path(p.file).relative_to(raw).as_posix(), p.message.split(":")[0]) for p in problems] == [
        ("p00/trials.csv", "edited or damaged"), ("p01/forces.csv", "listed in SHA256SUMS but missing")]
    assert [p.file for p in validate_path(raw)][:2] == [str(trials), str(raw / "p01" / "forces.csv")]


def test_a_participant_not_in_the_manifest_is_read_as_it_is(raw):
    write_participant(raw / "p02", *valid_rows(4, 5))
    table, issues = load_raw(raw)
    assert issues.empty and sorted(table.participant.unique()) == ["p00", "p01", "p02"] and len(table) == 9


def test_a_bad_manifest_line_is_named_with_its_line_and_paths_may_not_leave_the_folder(raw):
    text = (raw / MANIFEST).read_text()
    (raw / MANIFEST).write_text(text + "not a checksum line\n" + "0" * 64 + "  ../outside.csv\n")
    problems = check_manifest(raw)
    assert [(p.file, p.row) for p in problems] == [(str(raw / MANIFEST), 5), (str(raw / MANIFEST), 6)]
    assert all("expected '<sha256 hex>  <path inside the folder>'" in p.message for p in problems)


def test_a_raw_root_without_a_manifest_is_not_checked(tmp_path):
    write_participant(tmp_path / "raw" / "p00", *valid_rows(2, 5))
    assert check_manifest(tmp_path / "raw") == [] and manifest_status(tmp_path / "raw") == "no SHA256SUMS"


def test_the_manifest_agrees_with_sha256sum(raw):
    sha256sum = shutil.which("sha256sum")
    if sha256sum is None:
        pytest.skip("no sha256sum on this machine")
    import subprocess

    done = subprocess.run([sha256sum, "-c", "--quiet", MANIFEST], cwd=raw, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_dataset_name_is_the_path_in_the_project_never_a_machine_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data" / "raw").mkdir(parents=True)
    assert dataset_name("data/raw") == "data/raw" and dataset_name("./data/raw/") == "data/raw"
    assert dataset_name(tmp_path / "data" / "raw") == "data/raw"
    assert dataset_name("/mnt/lab/recordings") == "recordings"


def test_a_listed_file_replaced_by_a_fifo_or_link_is_named_and_not_read(raw, tmp_path, no_blocking):
    (tmp_path / "secret").write_text("SECRET-LINE-4242\n")
    make_special(raw / "p00" / "forces.csv", "fifo")
    make_special(raw / "p01" / "trials.csv", "symlink", target=tmp_path / "secret")
    problems = check_manifest(raw)
    assert [(Path(p.file).relative_to(raw).as_posix(), p.message) for p in problems] == [
        ("p00/forces.csv", "listed in SHA256SUMS but is a FIFO (named pipe): expected the regular file it lists; "
                           "it was not read"),
        ("p01/trials.csv", "listed in SHA256SUMS but is a symbolic link: expected the regular file it lists; "
                           "it was not read")]
    with pytest.raises(RawDataError, match="is a FIFO"):
        load_raw(raw)

"""Fingerprints (``forcelang.rawdata.fingerprint``): the raw root's digest follows the bytes; per-trial hashes
recognise a copied participant and tell a changed one apart."""

from __future__ import annotations

import shutil

from conftest import valid_rows, write_participant
from forcelang.rawdata import data_fingerprint, participant_trial_hashes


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

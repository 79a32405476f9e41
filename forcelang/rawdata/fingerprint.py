"""Fingerprints of raw data: one digest of a whole raw root, and one digest per valid trial.

Where it sits: beside ``raw -> ingest``, read-only. :func:`data_fingerprint` tags every MLflow run with the raw data
it saw (``forcelang.tracking``); :func:`participant_trial_hashes` lets ``add-participant`` recognise a participant
that is already in the raw folder under another name or with renumbered trials.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from forcelang.rawdata.layout import FORCES, TRIALS, open_regular, participant_folders, special_kind


def data_fingerprint(raw_dir: str | Path) -> dict:
    """``{"sha256": digest of every participant's CSV paths (relative) and bytes, "participants": [names]}``.

    Only regular files are read (a link or FIFO is no data ingest would use: its validation refuses it)."""
    raw_dir = Path(raw_dir)
    folders = participant_folders(raw_dir)
    digest = hashlib.sha256()
    files = sorted(f for folder in folders for f in (folder / TRIALS, folder / FORCES)
                   if special_kind(f) is None and f.is_file())
    for file in files:
        digest.update(file.relative_to(raw_dir).as_posix().encode() + b"\0")
        with os.fdopen(open_regular(file), "rb") as fh:
            digest.update(hashlib.sha256(fh.read()).digest())
    return {"sha256": digest.hexdigest(), "participants": [f.name for f in folders]}


def participant_trial_hashes(folder: str | Path) -> set[str]:
    """A sha256 per valid trial of its label (phrase, modifier, direction) and samples, independent of the folder
    name, the procedure and the trial id, so that a copied or renumbered participant is recognised."""
    from forcelang.rawdata.loading import read_participant  # the validation machinery, only where it is needed
    from forcelang.schemas import SAMPLE_COLUMNS

    table, _ = read_participant(folder)
    hashes = set()
    for row in table.itertuples(index=False):
        digest = hashlib.sha256("\0".join((row.phrase, row.modifier, row.direction)).encode())
        for column in SAMPLE_COLUMNS:
            digest.update(np.ascontiguousarray(getattr(row, column), dtype="<f8").tobytes())
        hashes.add(digest.hexdigest())
    return hashes

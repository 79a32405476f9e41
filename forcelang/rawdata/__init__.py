"""Raw participant data (docs/method.md §2): validation, loading, fingerprints and the importer of the authors' pickles.

Data flow: ``pickles --import_pickles--> data/raw/<participant>/{trials,forces}.csv --load_raw--> ingest ->
data/interim/trials.parquet -> normalize -> ...``. One module per job:

- :mod:`~forcelang.rawdata.validation` validates CSV tables: a participant folder, or one forces table
  (:func:`validate_forces`, also what ``describe`` checks a recording with); it reads them through
  :mod:`~forcelang.rawdata.csv_text`, checks plausibility with :mod:`~forcelang.rawdata.plausibility`, and reports
  each finding as a :class:`Problem` (:mod:`~forcelang.rawdata.problems`)
- :mod:`~forcelang.rawdata.loading` a raw root -> the trials table and its issues (:func:`load_raw`,
  :func:`issues_frame`, :class:`RawDataError`)
- :mod:`~forcelang.rawdata.manifest` the ``SHA256SUMS`` of a shipped raw root, checked before ingest reads it
- :mod:`~forcelang.rawdata.fingerprint` digests of the raw data (tracking, duplicate participants)
- :mod:`~forcelang.rawdata.pickle_import` the authors' pickles -> participant folders, through an allow-list unpickler
- :mod:`~forcelang.rawdata.layout` the two file names and which folders are participants

The names below are imported on first use (:pep:`562`): a caller that needs only the manifest or the fingerprint
does not load pandera and the validation tables with it.
"""

from __future__ import annotations

import importlib
from typing import Any

_HOME = {
    "data_fingerprint": "fingerprint", "participant_trial_hashes": "fingerprint",
    "ISSUE_COLUMNS": "loading", "TABLE_COLUMNS": "loading", "RawDataError": "loading", "issues_frame": "loading",
    "load_raw": "loading", "read_participant": "loading", "validate_path": "loading",
    "FORCES": "layout", "TRIALS": "layout", "NotRegularFile": "layout", "open_regular": "layout",
    "participant_folders": "layout", "special_kind": "layout",
    "MANIFEST": "manifest", "check_manifest": "manifest", "dataset_name": "manifest", "manifest_status": "manifest",
    "UnsafePickleError": "pickle_import", "import_pickles": "pickle_import", "load_trial_pickle": "pickle_import",
    "Problem": "problems",
    "check_participant": "validation", "read_forces": "validation", "special_file_problems": "validation",
    "validate_forces": "validation", "validate_participant": "validation",
}

__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))

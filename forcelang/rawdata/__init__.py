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
"""

from forcelang.rawdata.fingerprint import data_fingerprint, participant_trial_hashes
from forcelang.rawdata.loading import (
    ISSUE_COLUMNS, TABLE_COLUMNS, RawDataError, issues_frame, load_raw, participant_folders, read_participant,
    validate_path,
)
from forcelang.rawdata.manifest import MANIFEST, check_manifest, dataset_name, manifest_status
from forcelang.rawdata.pickle_import import UnsafePickleError, import_pickles, load_trial_pickle
from forcelang.rawdata.validation import (
    FORCES, TRIALS, Problem, check_participant, read_forces, validate_forces, validate_participant,
)

__all__ = [
    "FORCES", "ISSUE_COLUMNS", "MANIFEST", "TABLE_COLUMNS", "TRIALS", "Problem", "RawDataError", "UnsafePickleError",
    "check_manifest", "check_participant", "data_fingerprint", "dataset_name", "import_pickles", "issues_frame", "load_raw",
    "load_trial_pickle", "manifest_status", "participant_folders", "participant_trial_hashes", "read_forces",
    "read_participant", "validate_forces", "validate_participant", "validate_path",
]

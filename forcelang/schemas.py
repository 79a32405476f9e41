"""Pandera schemas of the two raw CSV files of a participant folder (docs/method.md §2): ``trials.csv`` and ``forces.csv``.

They hold the per-cell rules (types, finite numbers, MVV words, known procedures) and the uniqueness of trial ids;
``forcelang.rawdata.validation`` reads the files as text, validates them here with ``lazy=True`` so that every
failing cell is reported at once, and adds the checks that span rows or files (time order within a trial, trials
without samples).
Each column's ``description`` is the "expected ..." half of the error message a user sees.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pandera.pandas as pa
from pandera.typing import Series

from forcelang.vocab import DIRECTIONS, FORCE_AXES, MODIFIERS, PROCEDURES

TRIALS_COLUMNS: tuple[str, ...] = ("procedure", "trial", "phrase", "modifier", "direction")
#: The samples of a recording: time (s) and the force on each axis (N); a raw forces.csv adds the trial they are of.
SAMPLE_COLUMNS: tuple[str, ...] = ("t", *FORCE_AXES)
FORCES_COLUMNS: tuple[str, ...] = ("procedure", "trial", *SAMPLE_COLUMNS)

#: Allowed words of the vocabulary columns ("" = empty word); also the candidates for "did you mean" hints.
VOCABULARY: dict[str, tuple[str, ...]] = {
    "procedure": PROCEDURES,
    "modifier": ("",) + MODIFIERS,
    "direction": ("",) + DIRECTIONS,
}

_PROCEDURE = f"a procedure ({' or '.join(PROCEDURES)})"
_TRIAL = "an integer trial id"
_NUMBER = "a finite number"


def _finite(series: pd.Series) -> pd.Series:
    # Cells that failed coercion arrive as text; they count as failures here too and are deduplicated by rawdata.
    return pd.Series(np.isfinite(pd.to_numeric(series, errors="coerce")), index=series.index)


class TrialsSchema(pa.DataFrameModel):
    """``trials.csv``: one row per trial, ``(procedure, trial)`` unique."""

    procedure: Series[str] = pa.Field(isin=VOCABULARY["procedure"], description=_PROCEDURE)
    trial: Series[np.int64] = pa.Field(description=_TRIAL)
    phrase: Series[str] = pa.Field(description="the phrase text")
    modifier: Series[str] = pa.Field(isin=VOCABULARY["modifier"], description="an MVV modifier or empty")
    direction: Series[str] = pa.Field(isin=VOCABULARY["direction"], description="an MVV direction or empty")

    class Config:
        strict = True
        coerce = True
        unique = ["procedure", "trial"]


class ForcesSchema(pa.DataFrameModel):
    """``forces.csv``: one row per sample; time in seconds, forces in newtons."""

    procedure: Series[str] = pa.Field(isin=VOCABULARY["procedure"], description=_PROCEDURE)
    trial: Series[np.int64] = pa.Field(description=_TRIAL)
    t: Series[np.float64] = pa.Field(description=_NUMBER)
    fx: Series[np.float64] = pa.Field(description=_NUMBER)
    fy: Series[np.float64] = pa.Field(description=_NUMBER)
    fz: Series[np.float64] = pa.Field(description=_NUMBER)

    @pa.check("t", "fx", "fy", "fz", name="finite")
    def finite(cls, series: pd.Series) -> pd.Series:
        return _finite(series)

    class Config:
        strict = True
        coerce = True


#: The schema of each raw file, by file name.
SCHEMAS: dict[str, type[pa.DataFrameModel]] = {"trials.csv": TrialsSchema, "forces.csv": ForcesSchema}
COLUMNS: dict[str, tuple[str, ...]] = {"trials.csv": TRIALS_COLUMNS, "forces.csv": FORCES_COLUMNS}

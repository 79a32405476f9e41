"""Plausibility of a forces table beyond its cells: time increasing within each trial, a start before T, a clock
in seconds, some force, forces within ``data.max_force_newtons`` (:class:`Limits`, :func:`limits`).

Where it sits: in ``data/raw/<participant>/forces.csv -> ingest``, after :mod:`~forcelang.rawdata.csv_text` has
read the table and its cells have passed the schema: :mod:`~forcelang.rawdata.validation` runs these checks on the
typed rows and reports their failures (rows of ``FAILURE_COLUMNS``) and problems with the others.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

from forcelang.io import load_params
from forcelang.rawdata.problems import FAILURE_COLUMNS, MORE_ROWS_SHOWN, Problem, also
from forcelang.vocab import FORCE_AXES

#: A trial whose samples span more than this many T, or whose median time step is over _MS_STEP seconds (judged
#: on trials of at least _MS_MIN_SAMPLES samples: two samples far apart are a short recording, not a unit), reads
#: as a clock in milliseconds (docs/method.md §2 asks for seconds; the digitized trials last 0.2-6.8 s, steps 0.3-11 ms).
_MS_SPAN_FACTOR = 10.0
_MS_STEP = 1.0
_MS_MIN_SAMPLES = 5
#: A trial whose largest |F| over the three axes is under this many newtons recorded no force: it has no
#: participant scale (preprocess.normalize max_abs / rms divide by it).
_NO_FORCE = 1e-6
_SHIPPED_PARAMS = Path(__file__).resolve().parents[2] / "params.yaml"


@dataclass(frozen=True)
class Limits:
    """What a plausible recording stays within beyond its cells: every trial starts before ``duration`` (T,
    ``preprocess.duration``, seconds) and every |fx|, |fy|, |fz| is at most ``max_force`` (``data.max_force_newtons``)."""

    duration: float
    max_force: float

    @classmethod
    def from_params(cls, params: Mapping) -> Limits:
        return cls(float(params["preprocess"]["duration"]), float(params["data"]["max_force_newtons"]))


def limits(duration: float | None = None, max_force: float | None = None) -> Limits:
    """The limits tables are validated against: those given; each one not given from the project's params
    (``params.yaml`` of the working directory, where DVC and the CLI run, when it declares both keys; else the
    ``params.yaml`` shipped beside the package)."""
    if duration is None or max_force is None:
        for path in (Path("params.yaml"), _SHIPPED_PARAMS):
            try:
                project = Limits.from_params(load_params(path))
                break
            except (OSError, KeyError, TypeError, ValueError):
                continue
        else:
            raise ValueError("no preprocess.duration / data.max_force_newtons in params.yaml: pass duration= and "
                             "max_force=")
        duration = project.duration if duration is None else duration
        max_force = project.max_force if max_force is None else max_force
    return Limits(float(duration), float(max_force))



def keys_of(forces: pd.DataFrame, keyed: bool) -> np.ndarray:
    """Each row's trial as one integer (0 for a recording): grouping by it factorizes the keys only once."""
    if not keyed:
        return np.zeros(len(forces), dtype=np.int64)
    code = forces["procedure"].cat.codes.to_numpy().astype(np.int64)  # two procedures: one bit
    return forces["trial"].to_numpy(dtype=np.int64) * 2 + code  # distinct for trial ids under 2**62


#: Trials whose rows are contiguous (the usual file) are checked on their runs of rows, without grouping; up to
#: this many runs (a median each), beyond that as groups.
_MAX_RUNS = 100_000


def runs(keys: np.ndarray) -> np.ndarray | None:
    """The first position of each trial's rows when every trial's rows are one contiguous run (``keys``: each
    row's trial, :func:`keys_of`), in file order; None when some trial's rows are split or there are no rows."""
    if not len(keys):
        return None
    starts = np.concatenate([[0], np.flatnonzero(keys[1:] != keys[:-1]) + 1])
    if len(starts) > _MAX_RUNS or len(np.unique(keys[starts])) != len(starts):
        return None
    return starts


def time_failures(lines: np.ndarray, forces: pd.DataFrame, keyed: bool, keys: np.ndarray,
                   starts: np.ndarray | None = None) -> pd.DataFrame:
    """Samples whose time is not after the previous sample of the same trial (of the recording), in file order.

    ``forces`` holds the coerced rows that passed the cell checks, indexed by record; ``lines[record]`` its line;
    ``keys`` each row's trial (:func:`keys_of`); ``starts`` the first row of each run when trials are contiguous
    (:func:`runs`): the previous sample is then the row before, and nothing is grouped.
    """
    t = forces["t"].to_numpy()
    if starts is not None:
        at = np.flatnonzero(t[:-1] >= t[1:]) + 1
        at = at[~np.isin(at, starts)]
        previous, previous_index = t[at - 1], forces.index.to_numpy()[at - 1]
    else:
        def previous_of(series: pd.Series) -> np.ndarray:
            return series.groupby(keys, sort=False, observed=True).shift().to_numpy()

        previous = previous_of(forces["t"])
        at = np.flatnonzero(previous >= t)
        previous = previous[at]
        previous_index = previous_of(pd.Series(forces.index, index=forces.index))[at]
    bad = forces.iloc[at]
    first = set(bad.drop_duplicates(["procedure", "trial"]).index if keyed else bad.index[:1])
    return pd.DataFrame([
        (i, "t", "order", row.t,
         f"time not strictly increasing{f' within {row.procedure} trial {row.trial}' if keyed else ''}: expected "
         f"t > {float(previous[k])!r} (row {lines[int(previous_index[k])]}), found {float(row.t)!r}"
         if i in first else None)
        for k, (i, row) in enumerate(zip(bad.index, bad.itertuples(index=False)))
    ], columns=FAILURE_COLUMNS)


def trial_failures(forces: pd.DataFrame, keyed: bool, keys: np.ndarray, limits: Limits,
                    starts: np.ndarray | None = None) -> pd.DataFrame:
    """Trials (or the recording) that resampling cannot use or that are not a recording in seconds and newtons:
    a start at or after T, a clock that reads as milliseconds, no force at all; each at the trial's first row.
    ``starts``: see :func:`time_failures` (each trial's figures from its run of rows, as the groups give them)."""
    if forces.empty:
        return pd.DataFrame(columns=FAILURE_COLUMNS)
    t = forces["t"]
    if starts is not None:
        values = t.to_numpy()
        ends = np.append(starts[1:], len(values))
        start, count = values[starts], ends - starts
        with np.errstate(over="ignore", invalid="ignore"):
            span = values[ends - 1] - start
            step = np.array([np.median(values[a + 1:b] - values[a:b - 1]) if b - a > 1 else np.nan
                             for a, b in zip(starts.tolist(), ends.tolist())], dtype=np.float64)
        peak = np.abs(forces[FORCE_AXES[0]].to_numpy())
        for axis in FORCE_AXES[1:]:
            np.maximum(peak, np.abs(forces[axis].to_numpy()), out=peak)
        peak = np.maximum.reduceat(peak, starts)
        heads = forces.iloc[starts]
    else:
        grouped = t.groupby(keys, sort=False, observed=True)
        first = (grouped.cumcount() == 0).to_numpy()

        def per_trial(series: pd.Series, how: str) -> np.ndarray:
            return series.groupby(keys, sort=False, observed=True).transform(how).to_numpy()[first]

        start, count = t.to_numpy()[first], per_trial(t, "size")
        with np.errstate(over="ignore", invalid="ignore"):
            span = per_trial(t, "last") - start
        step = per_trial(grouped.diff(), "median")
        peak = per_trial(pd.Series(np.maximum.reduce([np.abs(forces[a].to_numpy()) for a in FORCE_AXES]),
                                   index=forces.index), "max")
        heads = forces[first]
    rows = []
    for i, (index, head) in enumerate(zip(heads.index, heads.itertuples(index=False))):
        within = f" in {head.procedure} trial {head.trial}" if keyed else ""
        if not start[i] < limits.duration:
            rows.append((index, "t", "start", start[i], f"trial starts at or after T{within}: first sample at "
                         f"t = {float(start[i])!r} s, expected t < T = {limits.duration:g} s (preprocess.duration): "
                         "resampling keeps [t0, T], which holds nothing"))
        if span[i] > _MS_SPAN_FACTOR * limits.duration or (count[i] >= _MS_MIN_SAMPLES and step[i] > _MS_STEP):
            rows.append((index, "t", "unit", start[i], f"time looks like milliseconds, not seconds{within}: the "
                         f"samples span {span[i]:g} with a median step of {step[i]:g}; expected t in seconds "
                         f"(docs/method.md §2): a trial under {_MS_SPAN_FACTOR:g} T = {_MS_SPAN_FACTOR * limits.duration:g} "
                         f"s long with a median step under {_MS_STEP:g} s"))
        if keyed and not peak[i] >= _NO_FORCE:
            rows.append((index, None, "no_force", peak[i], f"no force recorded{within}: every |fx|, |fy|, |fz| "
                         f"is under {_NO_FORCE:g} N (largest {peak[i]:g} N); expected a push: a trial without "
                         "force has no scale for preprocess.normalize"))
    return pd.DataFrame(rows, columns=FAILURE_COLUMNS)



def range_problems(file: str, forces: pd.DataFrame, lines: np.ndarray, keyed: bool,
                    limits: Limits) -> list[Problem]:
    """Forces beyond ``limits.max_force``: one problem per (axis, trial), its first row, the others listed after.
    Grouped on arrays, not rows, since a file in another unit has every sample out of range."""
    problems = []
    for axis in FORCE_AXES:
        values = forces[axis].to_numpy()
        with np.errstate(invalid="ignore"):
            at = np.flatnonzero(~(np.abs(values) <= limits.max_force))
        if not at.size:
            continue
        frame = pd.DataFrame({"at": at, "trial": forces["trial"].to_numpy()[at] if keyed else 0,
                              "procedure": forces["procedure"].to_numpy()[at] if keyed else ""})
        for (procedure, trial), group in frame.groupby(["procedure", "trial"], sort=False):
            rows = lines[forces.index.to_numpy()[group["at"].to_numpy()[:1 + MORE_ROWS_SHOWN]]]
            found = float(values[group["at"].iloc[0]])
            problems.append(Problem(
                file, int(rows[0]), axis, f"implausible force: expected |{axis}| <= {limits.max_force:g} N "
                f"(data.max_force_newtons), found {found!r}; forces are in newtons (docs/method.md §2)" + also(rows, len(group)),
                procedure=str(procedure) if keyed else None, trial=int(trial) if keyed else None))
    return problems

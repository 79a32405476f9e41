"""Validation promises acceptance: whatever ``load_raw(..., on_invalid="skip")`` keeps, normalize and resample accept
for every ``preprocess.normalize`` and ``trim``, with finite profiles (property-based, hypothesis).

The generated participants mix plausible trials with the faults a recording has (:data:`FAULTS`): unsorted, repeated
or missing times, a first sample at or after T, a clock in milliseconds, NaN / infinite / huge forces, all-zero,
empty and one-sample trials, words outside the MVV. The test also checks that trials do get through.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import write_participant
from forcelang import vocab
from forcelang.preprocess import NORMALIZE_METHODS, TRIMS, normalize, profiles
from forcelang.rawdata import RawDataError, load_raw

T = 4.0
#: What can go wrong with one trial; ``None`` (most draws) leaves it a plausible recording.
FAULTS = (None, None, None, None, None, None, "nan_force", "inf_force", "huge_force", "zero_force", "late_start", "unsorted",
          "repeated_time", "nan_time", "milliseconds", "empty", "one_sample", "bad_word")


@st.composite
def trial(draw, index: int) -> tuple[list, list]:
    """One trials.csv row and its forces.csv rows: a ramp in time with forces within a human's range, and at most
    one fault from :data:`FAULTS`."""
    fault = draw(st.sampled_from(FAULTS))
    modifier = draw(st.sampled_from(["", *vocab.MODIFIERS[:3]]))
    direction = "sideways" if fault == "bad_word" else draw(st.sampled_from(["left", "up", "down-forward", ""]))
    n = {"empty": 0, "one_sample": 1}.get(fault, draw(st.integers(2, 12)))
    start = draw(st.floats(4.0, 6.0) if fault == "late_start" else st.floats(0.0, 3.9))
    steps = draw(st.lists(st.floats(0.001, 0.5), min_size=n, max_size=n))
    times = [start + sum(steps[:k]) for k in range(n)]
    forces = [draw(st.lists(st.floats(-200.0, 200.0, allow_nan=False), min_size=3, max_size=3)) for _ in times]
    k = draw(st.integers(0, max(n - 1, 0)))
    if n and fault in ("nan_force", "inf_force", "huge_force"):
        forces[k][draw(st.integers(0, 2))] = {"nan_force": float("nan"), "inf_force": float("inf"),
                                              "huge_force": 1e300}[fault]
    elif fault == "zero_force":
        forces = [[0.0, 0.0, 0.0] for _ in times]
    elif n > 1 and fault in ("unsorted", "repeated_time"):
        times[k], times[k - 1] = (times[k - 1], times[k]) if fault == "unsorted" else (times[k - 1], times[k - 1])
    elif n and fault == "nan_time":
        times[k] = float("nan")
    elif fault == "milliseconds":
        times = [1000.0 * t for t in times]
    trial_row = ["phrase_to_force", index, f"move {direction}", modifier, direction]
    return trial_row, [["phrase_to_force", index, t, *f] for t, f in zip(times, forces)]


@st.composite
def participant(draw) -> tuple[list, list]:
    trials, forces = [], []
    for i in range(draw(st.integers(1, 4))):
        t_row, f_rows = draw(trial(i))
        trials.append(t_row)
        forces.extend(f_rows)
    return trials, forces


KEPT: list[int] = []  # trials kept per example: the property is only worth something if many get through


@settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(people=st.lists(participant(), min_size=1, max_size=2))
def test_what_validation_keeps_normalize_and_resample_accept(people):
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw"
        for k, (trials, forces) in enumerate(people):
            write_participant(raw / f"p{k:02d}", trials, forces)
        try:
            table, _ = load_raw(raw, on_invalid="skip", duration=T, max_force=1000.0)
        except RawDataError:
            return  # nothing valid left: refused, with every problem listed (nothing to promise)
    KEPT.append(len(table))
    for method in NORMALIZE_METHODS:
        normalized, stats = normalize(table, procedures=["phrase_to_force"], method=method)
        assert np.isfinite(stats["scale"]).all() and (stats["scale"] > 0).all()
        for trim in TRIMS:
            impulse, force, _, index = profiles(normalized, stats=stats, duration=T, steps=16, trim=trim)
            assert impulse.shape == (len(table), 48) and len(index) == len(table)
            assert np.isfinite(impulse).all() and np.isfinite(force).all()


def test_the_property_saw_trials_kept():
    """Runs after the property test (same module, file order): a generator that never got a trial past validation
    would make the promise vacuous."""
    assert len(KEPT) >= 30 and sum(KEPT) >= 60, KEPT

"""Scaling, trim / zero-end / resample and integration (forcelang.preprocess) against hand-computed cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from forcelang import preprocess
from forcelang.preprocess import (
    impulse_to_force,
    integrate,
    normalize,
    participant_scales,
    predicted_force,
    preprocess_recording,
    profiles,
    resample_trial,
    savgol_force,
)


def trial_row(participant: str, procedure: str, trial: int, t, fx, fy=None, fz=None, direction: str = "left") -> dict:
    n = len(t)
    return {
        "participant": participant,
        "procedure": procedure,
        "trial": trial,
        "phrase": direction,
        "modifier": "",
        "direction": direction,
        "t": np.asarray(t, dtype=float),
        "fx": np.asarray(fx, dtype=float),
        "fy": np.zeros(n) if fy is None else np.asarray(fy, dtype=float),
        "fz": np.zeros(n) if fz is None else np.asarray(fz, dtype=float),
    }


def forces_of(fx, fy=None, fz=None) -> np.ndarray:
    n = len(fx)
    return np.column_stack([fx, np.zeros(n) if fy is None else fy, np.zeros(n) if fz is None else fz])


# ---- resample_trial ---------------------------------------------------------------------------------------------

def test_irregular_clock_resamples_to_hand_computed_values():
    # samples at 0, 0.5, 2.5 s; zero end: the 2.5 s sample becomes 0 and a 0 is appended at T = 4.
    out = resample_trial(np.array([0.0, 0.5, 2.5]), forces_of([1.0, 3.0, 5.0]), duration=4.0, steps=5)
    assert out.shape == (3, 5)
    np.testing.assert_allclose(out[0], [1.0, 2.25, 0.75, 0.0, 0.0])
    np.testing.assert_array_equal(out[1:], 0.0)


def test_trial_longer_than_duration_is_trimmed_strictly_by_default():
    t = np.arange(7.0)  # 0..6 s
    long = resample_trial(t, forces_of([1, 1, 1, 1, 1, 100, 100]), duration=4.0, steps=9)
    short = resample_trial(t[:5], forces_of([1, 1, 1, 1, 1]), duration=4.0, steps=9)
    np.testing.assert_allclose(long, short)
    # The authors' `time < 4`: samples 0..3 s kept, the one at 3 s zeroed, a zero appended at 4 s.
    np.testing.assert_allclose(long[0], [1, 1, 1, 1, 1, 0.5, 0, 0, 0])
    # inclusive: the sample at exactly 4 s is kept (and zeroed), so 1 N lasts until 3 s.
    inclusive = resample_trial(t, forces_of([1, 1, 1, 1, 1, 100, 100]), duration=4.0, steps=9, trim="inclusive")
    np.testing.assert_allclose(inclusive[0], [1, 1, 1, 1, 1, 1, 1, 0.5, 0])
    with pytest.raises(ValueError, match="preprocess.trim must be one of strict, inclusive"):
        resample_trial(t, forces_of([1] * 7), trim="loose")


def test_zero_end_convention():
    exact_end = resample_trial(np.array([0.0, 2.0, 4.0]), forces_of([2.0, 2.0, 2.0]), duration=4.0, steps=5)
    np.testing.assert_allclose(exact_end[0], [2, 1, 0, 0, 0])  # strict: the sample at T dropped, 2 s zeroed
    inclusive = resample_trial(np.array([0.0, 2.0, 4.0]), forces_of([2.0, 2.0, 2.0]), duration=4.0, steps=5,
                               trim="inclusive")
    np.testing.assert_allclose(inclusive[0], [2, 2, 2, 1, 0])  # the sample at T itself is set to 0, none appended
    early_end = resample_trial(np.array([0.0, 1.0, 2.0]), forces_of([2.0, 2.0, 2.0]), duration=4.0, steps=5)
    np.testing.assert_allclose(early_end[0], [2, 2, 0, 0, 0])  # zero at the last sample, zero until T


def test_late_start_resamples_on_its_own_window():
    out = resample_trial(np.array([1.0, 2.0]), forces_of([4.0, 4.0]), duration=3.0, steps=3)
    np.testing.assert_allclose(out[0], [4.0, 0.0, 0.0])  # grid 1, 2, 3 s


@pytest.mark.parametrize(
    "t, message",
    [([4.0, 5.0], "start before T"), ([0.0, 1.0, 1.0], "strictly increasing"), ([], "no samples")],
)
def test_resample_rejects_unusable_trials(t, message):
    with pytest.raises(ValueError, match=message):
        resample_trial(np.array(t), np.zeros((len(t), 3)), duration=4.0, steps=8)


# ---- integrate / impulse_to_force -----------------------------------------------------------------------------

def test_constant_force_gives_linear_impulse():
    steps, duration, c = 256, 4.0, 2.5
    grid = np.linspace(0.0, duration, steps)
    force = resample_trial(grid, forces_of(np.zeros(steps), np.full(steps, c)), duration=duration, steps=steps)
    expected_force = np.full(steps, c)
    expected_force[-2:] = 0.0  # strict trim drops the sample at T; the last kept one is zeroed, a zero appended
    np.testing.assert_allclose(force[1], expected_force)
    impulse = integrate(force, duration=duration)
    dt = duration / steps  # the authors' 4 / 256
    expected = c * dt * np.minimum(np.arange(1, steps + 1), steps - 2)
    np.testing.assert_allclose(impulse[1], expected, rtol=1e-12)
    np.testing.assert_array_equal(impulse[[0, 2]], 0.0)


def test_integrate_is_rectangle_rule_on_batches():
    force = np.ones((2, 3, 4))
    np.testing.assert_allclose(integrate(force, duration=4.0), np.broadcast_to([1.0, 2.0, 3.0, 4.0], (2, 3, 4)))


def test_impulse_to_force_inverts_integrate():
    rng = np.random.default_rng(0)
    force = rng.normal(size=(5, 3, 16))
    impulse = integrate(force, duration=4.0).reshape(5, 48)
    np.testing.assert_allclose(impulse_to_force(impulse, duration=4.0, smooth=1), force, atol=1e-12)


def test_impulse_to_force_smooths_with_centred_average():
    force = np.zeros((3, 9))
    force[0, 4] = 3.0
    impulse = integrate(force, duration=9.0).reshape(-1)
    out = impulse_to_force(impulse, duration=9.0, smooth=3)
    np.testing.assert_allclose(out[0], [0, 0, 0, 1, 1, 1, 0, 0, 0], atol=1e-12)
    with pytest.raises(ValueError, match="odd"):
        impulse_to_force(impulse, duration=9.0, smooth=4)


def test_savgol_force_is_exact_on_smooth_impulses_and_has_no_end_spike():
    t = np.linspace(4.0 / 256, 4.0, 256)
    cubic = np.stack([t ** 3 - t, 0.5 * t ** 2, 0.0 * t])  # J(0) = 0: the prepended sample fits the polynomial
    force = savgol_force(cubic.reshape(-1), duration=4.0, window=33, order=3)
    np.testing.assert_allclose(force, np.stack([3 * t ** 2 - 1, t, 0 * t]), atol=1e-8)  # the ends included

    # a push that has ended, predicted with jitter and a last step off by 0.05 N·s (what a network gives)
    pulse = np.where(t < 2.0, np.sin(np.pi * t / 2.0) ** 2, 0.0)
    impulse = np.stack([integrate(pulse[None], duration=4.0)[0]] * 3)
    noisy = impulse + np.random.default_rng(0).normal(scale=0.002, size=impulse.shape)
    noisy[:, -1] += 0.05
    difference = impulse_to_force(noisy.reshape(-1), duration=4.0, smooth=9)
    smoothed = savgol_force(noisy.reshape(-1), duration=4.0, window=33, order=3)
    assert np.abs(difference[0, -1]) > 0.3  # the first difference turns the last step into a spike
    assert np.abs(smoothed[0, -1]) < 0.3 and np.abs(smoothed[0, -60:-20]).max() < 0.05  # at rest until the end
    assert np.abs(np.diff(smoothed[0])).mean() < 0.5 * np.abs(np.diff(difference[0])).mean()
    assert smoothed[0].max() == pytest.approx(1.0, abs=0.1)  # the peak of the push survives


def test_predicted_force_follows_the_translate_params():
    impulse = integrate(np.random.default_rng(1).normal(size=(3, 64)), duration=4.0).reshape(-1)
    savgol = {"differentiator": "savgol", "savgol_window": 9, "savgol_order": 2, "smooth": 3}
    np.testing.assert_array_equal(predicted_force(impulse, duration=4.0, options=savgol),
                                  savgol_force(impulse, duration=4.0, window=9, order=2))
    difference = {**savgol, "differentiator": "difference"}
    np.testing.assert_array_equal(predicted_force(impulse, duration=4.0, options=difference),
                                  impulse_to_force(impulse, duration=4.0, smooth=3))
    with pytest.raises(ValueError, match="differentiator"):
        predicted_force(impulse, duration=4.0, options={**savgol, "differentiator": "spline"})
    for window in (8, 2, 99):  # even, not above the degree, longer than the profile
        with pytest.raises(ValueError, match="savgol_window"):
            savgol_force(impulse, duration=4.0, window=window, order=2)


# ---- normalization -------------------------------------------------------------------------------------------

@pytest.fixture
def two_participants() -> pd.DataFrame:
    return pd.DataFrame(
        [
            trial_row("a", "phrase_to_force", 0, [0, 1], fx=[0.0, -4.0], fy=[2.0, 0.0]),
            trial_row("a", "phrase_to_force", 1, [0, 1], fx=[1.0, 0.0], fz=[3.0, -1.0]),
            trial_row("a", "force_to_phrase", 0, [0, 1], fx=[50.0, 0.0]),
            trial_row("b", "phrase_to_force", 0, [0, 1], fx=[0.0, 10.0]),
        ]
    )


def test_max_abs_scales_per_participant_and_keeps_zero_and_signs(two_participants):
    normalized, stats = normalize(two_participants, procedures=["phrase_to_force"], method="max_abs")
    # the force_to_phrase trial (50 N) is dropped before the statistics
    assert stats.to_dict("list") == {"participant": ["a", "b"], "method": ["max_abs", "max_abs"], "scale": [4.0, 10.0]}
    assert list(normalized["procedure"]) == ["phrase_to_force"] * 3
    np.testing.assert_array_equal(normalized.loc[0, "fx"], [0.0, -1.0])
    np.testing.assert_array_equal(normalized.loc[0, "fy"], [0.5, 0.0])
    np.testing.assert_array_equal(normalized.loc[1, "fz"], [0.75, -0.25])
    np.testing.assert_array_equal(normalized.loc[2, "fx"], [0.0, 1.0])
    np.testing.assert_array_equal(normalized.loc[0, "t"], [0.0, 1.0])


def test_rms_and_none(two_participants):
    rms = participant_scales(two_participants[two_participants["participant"] == "b"], "rms")
    # participant b: samples 0, 10 (fx) and four zeros (fy, fz) -> sqrt(100 / 6)
    assert rms["scale"].item() == pytest.approx(np.sqrt(100.0 / 6.0))
    normalized, stats = normalize(two_participants, procedures=["phrase_to_force", "force_to_phrase"], method="none")
    assert list(stats["scale"]) == [1.0, 1.0]
    for axis in ("fx", "fy", "fz"):
        for got, raw in zip(normalized[axis], two_participants[axis]):
            np.testing.assert_array_equal(got, raw)


def test_bad_normalization_requests_are_clear(two_participants):
    with pytest.raises(ValueError, match="none, max_abs, rms, dataset_max_abs"):
        participant_scales(two_participants, "minmax")
    with pytest.raises(ValueError, match="no trials of procedures"):
        robot_only = two_participants[two_participants["procedure"] == "force_to_phrase"]
        normalize(robot_only, procedures=["phrase_to_force"], method="max_abs")
    with pytest.raises(ValueError, match="data.procedures"):
        normalize(two_participants, procedures=["phrase_to_forces"], method="max_abs")
    silent = pd.DataFrame([trial_row("quiet", "phrase_to_force", 0, [0, 1], fx=[0.0, 0.0])])
    with pytest.raises(ValueError, match="participant 'quiet'.*zero"):
        normalize(silent, procedures=["phrase_to_force"], method="max_abs")


# ---- profiles / preprocess_recording ---------------------------------------------------------------------------

def test_profiles_order_shapes_and_index(two_participants):
    shuffled = two_participants.iloc[[3, 1, 2, 0]]
    normalized, stats = normalize(shuffled, procedures=["phrase_to_force", "force_to_phrase"], method="max_abs")
    impulse, force, t, index = profiles(normalized, stats=stats, duration=4.0, steps=8)
    assert impulse.shape == (4, 24) and impulse.dtype == np.float32
    assert force.shape == (4, 3, 8) and force.dtype == np.float32
    np.testing.assert_array_equal(t, np.linspace(0.0, 4.0, 8))
    assert list(index.columns) == preprocess.INDEX_COLUMNS
    assert list(index["row"]) == [0, 1, 2, 3]
    assert list(zip(index["participant"], index["procedure"], index["trial"])) == [
        ("a", "force_to_phrase", 0),
        ("a", "phrase_to_force", 0),
        ("a", "phrase_to_force", 1),
        ("b", "phrase_to_force", 0),
    ]
    assert list(index["scale"]) == [50.0, 50.0, 50.0, 10.0]
    np.testing.assert_allclose(impulse, integrate(force.astype(float), duration=4.0).reshape(4, 24), rtol=1e-6)


def test_preprocess_recording_matches_the_pipeline(two_participants):
    normalized, stats = normalize(two_participants, procedures=["phrase_to_force"], method="max_abs")
    impulse, _, _, index = profiles(normalized, stats=stats, duration=4.0, steps=16)
    raw = two_participants.iloc[1]
    one = preprocess_recording(
        raw["t"], np.column_stack([raw["fx"], raw["fy"], raw["fz"]]), scale=4.0, duration=4.0, steps=16
    )
    assert one.dtype == np.float32
    np.testing.assert_array_equal(one, impulse[1])


def read_raw_table(root: Path) -> pd.DataFrame:
    """The ingest table layout built straight from participant CSVs (independent of forcelang.rawdata)."""
    tables = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        trials = pd.read_csv(folder / "trials.csv", keep_default_na=False)
        samples = pd.read_csv(folder / "forces.csv").groupby(["procedure", "trial"], sort=False)
        lists = samples.agg(list).reset_index()
        table = trials.merge(lists, on=["procedure", "trial"], validate="one_to_one")
        table.insert(0, "participant", folder.name)
        tables.append(table)
    return pd.concat(tables, ignore_index=True)


def test_digitized_data_resamples_to_finite_profiles(digitized):
    table = read_raw_table(digitized)
    normalized, stats = normalize(table, procedures=["phrase_to_force", "force_to_phrase"], method="max_abs")
    impulse, force, _, index = profiles(normalized, stats=stats, duration=4.0, steps=256)
    assert impulse.shape == (654, 768) and len(index) == 654
    assert np.isfinite(impulse).all()
    assert np.abs(force).max() <= 1.0 + 1e-6  # max_abs scaling, and resampling never overshoots
    np.testing.assert_array_equal(force[:, :, -1], 0.0)


def test_dataset_max_abs_gives_every_participant_the_data_sets_largest_force(two_participants):
    normalized, stats = normalize(two_participants, procedures=["phrase_to_force"], method="dataset_max_abs")
    assert stats.to_dict("list") == {
        "participant": ["a", "b"], "method": ["dataset_max_abs"] * 2, "scale": [10.0, 10.0]}
    np.testing.assert_array_equal(normalized.loc[0, "fx"], [0.0, -0.4])


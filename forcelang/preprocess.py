"""From raw force samples to model inputs (docs/method.md §3): optional scaling, trim / zero-end / resample, impulse.

The defaults are the authors' ``Dataset.load`` (docs/method.md §9): no scaling, samples with ``t < T`` kept, the last kept
sample zeroed and a zero appended at ``T``, linear interpolation to ``N`` instants, cumulative sum times ``T / N``.

Data flow: ``data/interim/trials.parquet`` -> :func:`normalize` (stage ``normalize``) ->
``normalized.parquet`` + ``norm_stats.csv`` -> :func:`profiles` (stage ``resample``) -> ``profiles.npz`` +
``index.parquet``. :func:`preprocess_recording` runs the same steps on one new recording (``forcelang describe``)
and :func:`impulse_to_force` maps an impulse profile back to forces; :func:`predicted_force` does so for a
predicted one as ``forcelang translate`` does (a Savitzky-Golay differentiator by default); :func:`median_scale` is
the reference scale in newtons that a trained model's predictions are multiplied by.

Shapes: a trial's raw samples are ``t`` (n,) and ``forces`` (n, 3) in the order fx, fy, fz; a resampled force
tensor is (3, steps); an impulse profile is the flattened [Jx, Jy, Jz], (3 * steps,).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from forcelang import vocab
from forcelang.io import InputError

#: ``preprocess.normalize``: ``none`` (the authors' code, default), per participant ``max_abs`` / ``rms``, or one
#: scale for the whole data set, ``dataset_max_abs`` (the largest |F| of every participant's trials).
NORMALIZE_METHODS: tuple[str, ...] = ("none", "max_abs", "rms", "dataset_max_abs")
#: ``preprocess.trim``: ``strict`` keeps samples with ``t < T`` (the authors' code), ``inclusive`` with ``t <= T``.
TRIMS: tuple[str, ...] = ("strict", "inclusive")
KEYS: list[str] = ["participant", "procedure", "trial"]
INDEX_COLUMNS: list[str] = [
    "row", "participant", "procedure", "trial", "phrase", "modifier", "direction", "scale", "t0",
]


def participant_scales(table: pd.DataFrame, method: str) -> pd.DataFrame:
    """One row per participant of ``table``: ``participant, method, scale`` (newtons; scaled = newtons / scale).

    ``max_abs``: the largest |F| over every sample, all three axes, of the participant's trials in ``table``;
    ``rms``: the root mean square of those samples; ``dataset_max_abs``: the largest |F| of the whole ``table``, the
    same for every participant; ``none``: 1.0. Every statistic keeps zero at zero and the sign of every axis.
    """
    if method not in NORMALIZE_METHODS:
        raise ValueError(f"unknown normalization method {method!r}; expected one of {', '.join(NORMALIZE_METHODS)}")
    if method == "dataset_max_abs":
        whole = participant_scales(table.assign(participant="the data set"), "max_abs")["scale"].iloc[0]
        participants = sorted(table["participant"].unique())
        return pd.DataFrame({"participant": participants, "method": method, "scale": float(whole)})
    rows = []
    for participant, group in table.groupby("participant", sort=True):
        if method == "none":
            scale = 1.0
        else:
            samples = np.concatenate([np.asarray(x, dtype=float) for axis in vocab.FORCE_AXES for x in group[axis]])
            scale = float(np.max(np.abs(samples))) if method == "max_abs" else float(np.sqrt(np.mean(samples**2)))
            if not np.isfinite(scale) or scale <= 0.0:
                raise ValueError(
                    f"participant {participant!r}: {method} scale is {scale} (all {samples.size} force samples are "
                    f"zero or not finite), cannot normalize; check the recordings or use preprocess.normalize: none"
                )
        rows.append((participant, method, scale))
    return pd.DataFrame(rows, columns=["participant", "method", "scale"])


def normalize(table: pd.DataFrame, *, procedures: Sequence[str], method: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Keep the trials of ``procedures`` (a list or one name); divide their fx, fy, fz by the participant's scale.

    Returns the normalized table (same columns as ``table``, rows in its order) and the statistics of
    :func:`participant_scales`, computed on the kept trials only.
    """
    procedures = [procedures] if isinstance(procedures, str) else list(procedures)
    unknown = sorted(set(procedures) - set(vocab.PROCEDURES))
    if unknown or not procedures:
        raise ValueError(f"data.procedures must list some of {', '.join(vocab.PROCEDURES)}; got {procedures}")
    kept = table[table["procedure"].isin(procedures)].reset_index(drop=True)
    if kept.empty:
        present = sorted(table["procedure"].unique())
        raise ValueError(f"no trials of procedures {procedures} in the data (it holds: {', '.join(present) or 'none'})")
    stats = participant_scales(kept, method)
    scale = kept["participant"].map(stats.set_index("participant")["scale"]).to_numpy()
    normalized = kept.copy()
    for axis in vocab.FORCE_AXES:
        normalized[axis] = [np.asarray(x, dtype=float) / s for x, s in zip(kept[axis], scale)]
    return normalized, stats


def resample_trial(
    t: np.ndarray, forces: np.ndarray, *, duration: float = 4.0, steps: int = 256, trim: str = "strict"
) -> np.ndarray:
    """Force tensor (3, steps) of one trial, resampled linearly on ``np.linspace(t0, duration, steps)``.

    ``t0 = t[0]``, the trial's first sample time; the window is ``[t0, duration]`` in the recording's own clock,
    so ``duration`` is an absolute time, not a length: a trial whose clock starts at t0 = 0.5 s is resampled
    over the 3.5 s from 0.5 s to 4 s (the authors' convention; every trial in the shipped and digitized data
    starts at 0). Trim: ``strict`` keeps the samples with ``t < duration`` (the authors' code), ``inclusive`` also
    one at exactly ``duration``. The profile is taken to end at rest: the force at the last kept sample is set to
    zero and, if that sample lies before ``duration``, a zero sample is appended at ``duration`` -- so a trial ending
    at 2 s ramps linearly from its second-to-last sample to 0 at its last sample and stays 0 until 4 s, and the last
    column of the result is always 0.
    """
    if trim not in TRIMS:
        raise ValueError(f"preprocess.trim must be one of {', '.join(TRIMS)}, got {trim!r}")
    t = np.asarray(t, dtype=float)
    forces = np.asarray(forces, dtype=float)
    if t.ndim != 1 or forces.shape != (t.size, 3):
        raise ValueError(f"expected t (n,) and forces (n, 3), got {t.shape} and {forces.shape}")
    if t.size == 0 or not t[0] < duration:
        start = "no samples" if t.size == 0 else f"first sample at t = {t[0]} s"
        raise ValueError(f"trial has {start}; it must start before T = {duration} s")
    faults = np.flatnonzero(np.diff(t) <= 0.0)
    if faults.size:
        raise ValueError(f"sample times must be strictly increasing (first fault at sample {faults[0] + 1})")
    kept = int(np.searchsorted(t, duration, side="left" if trim == "strict" else "right"))
    t, forces = t[:kept], forces[:kept].copy()
    forces[-1] = 0.0
    if t[-1] < duration:
        t = np.append(t, duration)
        forces = np.vstack([forces, np.zeros(3)])
    grid = np.linspace(t[0], duration, steps)
    # Linear interpolation of all three axes at once: bracket each grid instant by its two samples.
    right = np.clip(np.searchsorted(t, grid, side="right"), 1, t.size - 1)
    left = right - 1
    weight = ((grid - t[left]) / (t[right] - t[left]))[:, None]
    return ((1.0 - weight) * forces[left] + weight * forces[right]).T


def integrate(force: np.ndarray, *, duration: float) -> np.ndarray:
    """Impulse profile of a force tensor (..., 3, steps): cumulative sum times T/N (rectangle rule, as the
    authors' code), same shape. ``J[..., a, i] = (T/N) * sum_{k <= i} F[..., a, k]``."""
    force = np.asarray(force)
    return np.cumsum(force, axis=-1) * (duration / force.shape[-1])


def final_impulse(impulse: np.ndarray) -> np.ndarray:
    """J(T) float64 (n, 3) of flattened impulse profiles (n, 3 * steps) laid out as [Jx, Jy, Jz]: each axis's last
    step."""
    impulse = np.asarray(impulse, dtype=np.float64)
    return impulse.reshape(len(impulse), 3, -1)[:, :, -1]


def impulse_to_force(impulse: np.ndarray, *, duration: float, smooth: int = 1) -> np.ndarray:
    """Forces (..., 3, steps) of flattened impulse profiles (..., 3 * steps): the exact inverse of
    :func:`integrate` (first difference divided by T/N, with J = 0 before the first step), then a centred
    moving average of odd width ``smooth`` along time (1 = none; edges repeat the end values)."""
    impulse = np.asarray(impulse, dtype=float)
    if impulse.shape[-1] % 3:
        raise ValueError(f"impulse profiles must have 3 * steps values, got {impulse.shape[-1]}")
    if smooth < 1 or smooth % 2 == 0:
        raise ValueError(f"smooth must be a positive odd window (1 = none) so the average stays centred, got {smooth}")
    steps = impulse.shape[-1] // 3
    j = impulse.reshape(*impulse.shape[:-1], 3, steps)
    force = np.diff(j, axis=-1, prepend=0.0) / (duration / steps)
    if smooth > 1:
        from scipy.ndimage import uniform_filter1d  # imported here: most stages never smooth, and every stage
                                                    # process would pay scipy's import
        force = uniform_filter1d(force, size=smooth, axis=-1, mode="nearest")
    return force


DIFFERENTIATORS = ("savgol", "difference")


def savgol_force(impulse: np.ndarray, *, duration: float, window: int, order: int) -> np.ndarray:
    """Forces (..., 3, steps) of flattened impulse profiles (..., 3 * steps) by a Savitzky-Golay differentiator: at
    each step the derivative of the degree-``order`` polynomial fitted by least squares to the ``window`` steps
    around it (``scipy.signal.savgol_filter(deriv=1)``), with ``J(0) = 0`` as the sample before the first step.
    Near the ends it differentiates the polynomial of the first / last full window (``mode="interp"``), so a
    predicted impulse's last steps do not make a spike, as a first difference there does."""
    impulse = np.asarray(impulse, dtype=float)
    if impulse.shape[-1] % 3:
        raise ValueError(f"impulse profiles must have 3 * steps values, got {impulse.shape[-1]}")
    steps = impulse.shape[-1] // 3
    if window % 2 == 0 or not order < window <= steps + 1:
        raise ValueError(f"translate.savgol_window must be odd, above translate.savgol_order ({order}) and at most "
                         f"{steps + 1} (the steps and J(0)), got {window}")
    j = impulse.reshape(*impulse.shape[:-1], 3, steps)
    j = np.concatenate([np.zeros((*j.shape[:-1], 1)), j], axis=-1)
    from scipy.signal import savgol_filter  # imported here, as uniform_filter1d in impulse_to_force

    force = savgol_filter(j, window, order, deriv=1, delta=duration / steps, axis=-1, mode="interp")
    return force[..., 1:]


def predicted_force(impulse: np.ndarray, *, duration: float, options: Mapping[str, Any]) -> np.ndarray:
    """The force curve (..., 3, steps) of a predicted impulse as ``translate`` (params section ``options``) makes
    it: ``differentiator: savgol`` (:func:`savgol_force` with ``savgol_window``, ``savgol_order``) or
    ``difference`` (:func:`impulse_to_force` smoothed over ``smooth`` steps)."""
    method = options["differentiator"]
    if method == "savgol":
        return savgol_force(impulse, duration=duration, window=int(options["savgol_window"]),
                            order=int(options["savgol_order"]))
    if method == "difference":
        return impulse_to_force(impulse, duration=duration, smooth=int(options["smooth"]))
    raise ValueError(f"translate.differentiator must be one of {', '.join(DIFFERENTIATORS)}, got {method!r}")


def preprocess_recording(
    t: np.ndarray, forces: np.ndarray, *, scale: float, duration: float, steps: int, trim: str = "strict"
) -> np.ndarray:
    """One raw recording (t (n,), forces (n, 3) in newtons) -> model input float32 (3 * steps,), exactly as the
    pipeline does: divide by the participant's ``scale``, :func:`resample_trial`, :func:`integrate`, flatten."""
    force = resample_trial(t, np.asarray(forces, dtype=float) / scale, duration=duration, steps=steps, trim=trim)
    return integrate(force, duration=duration).reshape(-1).astype(np.float32)


def profiles(
    table: pd.DataFrame, *, stats: pd.DataFrame, duration: float, steps: int, trim: str = "strict"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, pd.DataFrame]:
    """Model inputs of a normalized table (columns of ``normalized.parquet``) and its ``norm_stats``.

    Returns ``impulse`` float32 (n, 3 * steps) = [Jx, Jy, Jz] in scaled N·s, ``force`` float32 (n, 3, steps) in
    scaled N, ``t`` float64 (steps,) = ``linspace(0, duration, steps)`` (the instants of every trial that starts
    at 0; a trial starting at t0 uses ``linspace(t0, duration, steps)``, see :func:`resample_trial`), and the
    index table (``INDEX_COLUMNS``: row i describes row i of the arrays; ``scale`` from ``stats``, ``t0`` the
    trial's first sample time). Rows are ordered by (participant, procedure, trial).
    """
    table = table.sort_values(KEYS, kind="stable").reset_index(drop=True)
    scales = stats.set_index("participant")["scale"]
    missing = sorted(set(table["participant"]) - set(scales.index))
    if missing:
        raise ValueError(f"norm_stats has no scale for participant(s) {', '.join(map(str, missing))}")
    force = np.empty((len(table), 3, steps))
    for i, row in enumerate(table.itertuples(index=False)):
        samples = np.column_stack([row.fx, row.fy, row.fz])
        try:
            force[i] = resample_trial(np.asarray(row.t), samples, duration=duration, steps=steps, trim=trim)
        except ValueError as err:
            raise ValueError(f"participant {row.participant!r} {row.procedure} trial {row.trial}: {err}") from None
    impulse = integrate(force, duration=duration).reshape(len(table), 3 * steps)
    index = table[["participant", "procedure", "trial", "phrase", "modifier", "direction"]].copy()
    index.insert(0, "row", np.arange(len(table), dtype=np.int64))
    index["trial"] = index["trial"].astype(np.int64)
    index["scale"] = index["participant"].map(scales).astype(float)
    index["t0"] = [float(t[0]) for t in table["t"]]
    grid = np.linspace(0.0, duration, steps)
    return impulse.astype(np.float32), force.astype(np.float32), grid, index[INDEX_COLUMNS]


def median_scale(norm_stats: str | os.PathLike) -> float:
    """The median participant scale (N) of a ``norm_stats.csv``: the reference for predictions in newtons."""
    norm_stats = Path(norm_stats)
    if not norm_stats.is_file():
        raise FileNotFoundError(f"{norm_stats}: missing; it maps model outputs back to newtons. Run `dvc repro "
                                "normalize` in the project that trained the model, or pass a reference scale")
    scales = pd.read_csv(norm_stats)["scale"].to_numpy(dtype=float)
    if scales.size == 0:
        raise InputError(f"{norm_stats}: no participant scales; rerun `dvc repro normalize`")
    return float(np.median(scales))

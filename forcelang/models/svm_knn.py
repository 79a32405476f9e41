"""SVM_KNN, the paper's non-neural baseline (SPEC §5).

force -> phrase: the final impulse J(T) in R^3 feeds one RBF SVC per slot (modifier, direction).
phrase -> force: k-NN in binary phrase space over the distinct training phrases (each standing for the mean J(T)
of its trials; phrases tied with the k-th nearest are all averaged, so an unseen modifier/direction combination
gets every training phrase that shares a word with it) gives J(T); the profile is the
straight line from 0 at t0 to J(T) at T, sampled as ``J(T) * (i + 1) / steps`` for ``i = 0 .. steps - 1`` so that
the last step is exactly J(T) (the rectangle-rule impulse of a constant force has this shape).

Saved as ``model.skops`` (loaded with an allow-list of sklearn / numpy types, never arbitrary pickle) and
``config.json`` (name, params, library versions).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from sklearn.svm import SVC

from forcelang import io, vocab
from forcelang.models.base import Translator, library_versions, read_config, write_config
from forcelang.phrases import binary_encode, slot_targets
from forcelang.vocab import Phrase

_WEIGHTS = "model.skops"
#: The only types a saved SVM_KNN may contain; anything else in a model file is refused at load.
_TRUSTED_TYPES = frozenset(
    {
        "sklearn.svm._classes.SVC",
        "numpy.dtype",
        "numpy.ndarray",
        "numpy.float64",
        "numpy.float32",
        "numpy.int32",
        "numpy.int64",
        "builtins.int",
        "builtins.float",
        "builtins.str",
        "builtins.dict",
        "builtins.list",
        "builtins.tuple",
        "builtins.NoneType",
    }
)


def final_impulse(impulse: np.ndarray, steps: int) -> np.ndarray:
    """J(T) (n, 3) of flattened impulse profiles (n, 3 * steps) laid out as [Jx, Jy, Jz]."""
    impulse = np.asarray(impulse)
    if impulse.ndim != 2 or impulse.shape[1] != 3 * steps:
        raise ValueError(f"impulse must have shape (n, {3 * steps}) = [Jx, Jy, Jz] per trial, got {impulse.shape}")
    if not np.all(np.isfinite(impulse)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(impulse), axis=1))[0])
        raise ValueError(f"impulse: row {bad} holds a NaN or infinite value")
    return impulse.reshape(len(impulse), 3, steps)[:, :, -1].astype(np.float64)


def _fit_slot(x: np.ndarray, y: np.ndarray, *, C: float, gamma: str | float) -> SVC | int:
    classes = np.unique(y)
    if len(classes) == 1:
        return int(classes[0])
    return SVC(C=C, gamma=gamma, kernel="rbf").fit(x, y)


def _predict_slot(model: SVC | int, x: np.ndarray) -> np.ndarray:
    if isinstance(model, int):
        return np.full(len(x), model, dtype=np.int64)
    return model.predict(x).astype(np.int64)


class SvmKnn(Translator):
    """RBF SVC per phrase slot on J(T) for force -> phrase; k-NN over training phrases + linear ramp for
    phrase -> force."""

    name = "SVM_KNN"
    phrase_encoding = "binary"

    def __init__(self, *, C: float = 32.0, gamma: str | float = "scale", k: int = 1, steps: int = 256) -> None:
        if k < 1:
            raise ValueError(f"SVM_KNN.k must be >= 1, got {k}")
        self.C = float(C)
        self.gamma = gamma
        self.k = int(k)
        self.steps = int(steps)

    @property
    def params(self) -> dict[str, Any]:
        return {"C": self.C, "gamma": self.gamma, "k": self.k, "steps": self.steps}

    @property
    def config(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "phrase_encoding": self.phrase_encoding,
            "params": self.params,
            "versions": library_versions(),
        }

    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "SvmKnn":
        # progress: nothing iterates long enough here to deserve a bar.
        x = final_impulse(impulse, self.steps)
        phrases = [tuple(p) for p in phrases]
        if len(x) != len(phrases) or len(x) == 0:
            raise ValueError(
                f"fit: {len(x)} impulse rows but {len(phrases)} phrases; expected one phrase per row, at least one"
            )
        mods, dirs = slot_targets(phrases)
        self.modifier_ = _fit_slot(x, mods, C=self.C, gamma=self.gamma)
        self.direction_ = _fit_slot(x, dirs, C=self.C, gamma=self.gamma)
        # k-NN runs over distinct training phrases, each standing for the mean J(T) of its trials.
        codes = binary_encode(phrases)
        self.phrase_codes_, inverse = np.unique(codes, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        sums = np.zeros((len(self.phrase_codes_), 3))
        np.add.at(sums, inverse, x)
        self.phrase_final_ = sums / np.bincount(inverse)[:, None]
        return self

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        x = final_impulse(impulse, self.steps)
        mods = _predict_slot(self.modifier_, x)
        dirs = _predict_slot(self.direction_, x)
        return [(vocab.MODIFIER_SLOT[m], vocab.DIRECTION_SLOT[d]) for m, d in zip(mods, dirs)]

    def predict_final(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """J(T) (n, 3): mean over the k nearest distinct training phrases, every phrase tied with the k-th
        included (an unseen combination is equally far from all phrases sharing either word)."""
        codes = binary_encode(phrases).astype(np.float64)
        ref = self.phrase_codes_.astype(np.float64)
        # Squared distance of one-hot codes = 2 x number of differing slots, so it is exact in float.
        d2 = (codes**2).sum(1)[:, None] + (ref**2).sum(1)[None, :] - 2.0 * codes @ ref.T
        kth = np.sort(d2, axis=1)[:, min(self.k, len(ref)) - 1]
        chosen = d2 <= kth[:, None]
        return (chosen @ self.phrase_final_) / chosen.sum(1, keepdims=True)

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        ramp = np.arange(1, self.steps + 1, dtype=np.float64) / self.steps
        profiles = self.predict_final(phrases)[:, :, None] * ramp[None, None, :]
        return profiles.reshape(len(profiles), 3 * self.steps).astype(np.float32)

    # ---- files
    def save(self, path: str | os.PathLike) -> None:
        folder = Path(path)
        folder.mkdir(parents=True, exist_ok=True)
        state = {
            "modifier": self.modifier_,
            "direction": self.direction_,
            "phrase_codes": self.phrase_codes_,
            "phrase_final": self.phrase_final_,
        }
        import skops.io  # 2.5 s to import: only where a model file is written or read

        with io.atomic_path(folder / _WEIGHTS) as tmp:
            skops.io.dump(state, tmp)
        write_config(folder, self.config)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SvmKnn":
        folder = Path(path)
        config = read_config(folder, expect=cls.name)
        weights = folder / _WEIGHTS
        import skops.io

        untrusted = skops.io.get_untrusted_types(file=weights)
        refused = sorted(set(untrusted) - _TRUSTED_TYPES)
        if refused:
            raise ValueError(f"{weights}: refusing to load types outside the SVM_KNN allow-list: {refused}")
        state = skops.io.load(weights, trusted=untrusted)
        model = cls(**config["params"])
        model.modifier_ = state["modifier"]
        model.direction_ = state["direction"]
        model.phrase_codes_ = state["phrase_codes"]
        model.phrase_final_ = state["phrase_final"]
        return model

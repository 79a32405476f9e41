"""SVM_KNN, the paper's non-neural baseline (SPEC §5), as the authors' ``SVMKNNModel`` by default.

force -> phrase: the final impulse J(T) in R^3 feeds one RBF SVC (``C``, ``gamma``) per slot of the binary phrase
vector, predicting the slot's word label code (the authors' ``MultiOutputClassifier(SVC(C=32))``).

phrase -> force (``knn``):

- ``nearest_trials`` (the authors' code): the ``k`` nearest training *trials* by Euclidean distance over the integer
  label codes of the two slots (``BinaryVector.codes``), found by scikit-learn's ``NearestNeighbors`` as in that
  code; their mean J(T).
- ``phrase_mean``: k-NN over the distinct training phrases in one-hot space, each phrase standing for the mean J(T)
  of its trials; phrases tied with the k-th nearest are all averaged, so an unseen combination gets every training
  phrase that shares a word with it.

The profile is the straight line from 0 to J(T) (``ramp``): ``linspace`` = ``J(T) * i / (steps - 1)`` (the authors'
``np.linspace(0, J, 256)``), or ``cumulative`` = ``J(T) * (i + 1) / steps`` (the rectangle-rule impulse of a
constant force).

Saved as ``model.skops`` (loaded with an allow-list of sklearn / numpy types, never arbitrary pickle) and
``config.json`` (name, params, the binary vector, library versions).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from sklearn.neighbors import NearestNeighbors
from sklearn.svm import SVC

from forcelang import io
from forcelang.models.base import Translator, library_versions, read_config, write_config
from forcelang.phrases import BinaryVector
from forcelang.vocab import Phrase

_WEIGHTS = "model.skops"
KNN_METHODS = ("nearest_trials", "phrase_mean")
RAMPS = ("linspace", "cumulative")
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
    """RBF SVC per phrase slot on J(T) for force -> phrase; k-NN + linear ramp for phrase -> force."""

    name = "SVM_KNN"
    phrase_encoding = "binary"

    def __init__(
        self,
        *,
        C: float = 32.0,
        gamma: str | float = "scale",
        knn: str = "nearest_trials",
        k: int = 1,
        ramp: str = "linspace",
        steps: int = 256,
        binary: BinaryVector | None = None,
    ) -> None:
        if k < 1:
            raise ValueError(f"SVM_KNN.k must be >= 1, got {k}")
        if knn not in KNN_METHODS:
            raise ValueError(f"SVM_KNN.knn must be one of {', '.join(KNN_METHODS)}, got {knn!r}")
        if ramp not in RAMPS:
            raise ValueError(f"SVM_KNN.ramp must be one of {', '.join(RAMPS)}, got {ramp!r}")
        self.C = float(C)
        self.gamma = gamma
        self.knn = knn
        self.k = int(k)
        self.ramp = ramp
        self.steps = int(steps)
        #: The slots' word list; None until fit (then the training phrases' ``data_words``).
        self.binary = binary

    @property
    def params(self) -> dict[str, Any]:
        return {"C": self.C, "gamma": self.gamma, "knn": self.knn, "k": self.k, "ramp": self.ramp,
                "steps": self.steps}

    @property
    def config(self) -> dict[str, Any]:
        config = {
            "name": self.name,
            "phrase_encoding": self.phrase_encoding,
            "params": self.params,
            "versions": library_versions(),
        }
        if self.binary is not None:
            config["binary"] = self.binary.config
        return config

    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "SvmKnn":
        # progress: nothing iterates long enough here to deserve a bar.
        x = final_impulse(impulse, self.steps)
        phrases = [tuple(p) for p in phrases]
        if len(x) != len(phrases) or len(x) == 0:
            raise ValueError(
                f"fit: {len(x)} impulse rows but {len(phrases)} phrases; expected one phrase per row, at least one"
            )
        if self.binary is None:
            self.binary = BinaryVector.for_data("data_words", phrases)
        codes = self.binary.training_codes(phrases)
        self.modifier_ = _fit_slot(x, codes[:, 0], C=self.C, gamma=self.gamma)
        self.direction_ = _fit_slot(x, codes[:, 1], C=self.C, gamma=self.gamma)
        if self.knn == "nearest_trials":
            self.phrase_codes_, self.phrase_final_ = codes.astype(np.float64), x
        else:
            # k-NN over distinct training phrases, each standing for the mean J(T) of its trials.
            self.phrase_codes_, inverse = np.unique(self.binary.encode(phrases), axis=0, return_inverse=True)
            inverse = inverse.reshape(-1)
            sums = np.zeros((len(self.phrase_codes_), 3))
            np.add.at(sums, inverse, x)
            self.phrase_final_ = sums / np.bincount(inverse)[:, None]
        return self

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        x = final_impulse(impulse, self.steps)
        codes = np.stack([_predict_slot(self.modifier_, x), _predict_slot(self.direction_, x)], axis=1)
        return self.binary.phrases_from_codes(codes)

    def predict_final(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """J(T) (n, 3) of each phrase, by the ``knn`` method."""
        if self.knn == "nearest_trials":
            neighbours = NearestNeighbors(n_neighbors=min(self.k, len(self.phrase_codes_)))
            neighbours.fit(self.phrase_codes_)
            _, idx = neighbours.kneighbors(self.binary.codes(phrases).astype(np.float64))
            return self.phrase_final_[idx].mean(axis=1)
        codes = self.binary.encode(phrases).astype(np.float64)
        ref = self.phrase_codes_.astype(np.float64)
        # Squared distance of one-hot codes = 2 x number of differing slots, so it is exact in float.
        d2 = (codes**2).sum(1)[:, None] + (ref**2).sum(1)[None, :] - 2.0 * codes @ ref.T
        kth = np.sort(d2, axis=1)[:, min(self.k, len(ref)) - 1]
        chosen = d2 <= kth[:, None]
        return (chosen @ self.phrase_final_) / chosen.sum(1, keepdims=True)

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        if self.ramp == "linspace":
            ramp = np.linspace(0.0, 1.0, self.steps)
        else:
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
        if "binary" not in config:
            raise ValueError(f"{folder / 'config.json'}: an SVM_KNN config must hold its binary vector ('binary')")
        model = cls(**config["params"], binary=BinaryVector.from_config(config["binary"]))
        model.modifier_ = state["modifier"]
        model.direction_ = state["direction"]
        model.phrase_codes_ = state["phrase_codes"]
        model.phrase_final_ = state["phrase_final"]
        return model

"""SVM_KNN (architecture ``svm_knn``), the paper's non-neural baseline (docs/method.md §5), as the authors' ``SVMKNNModel``
by default.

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
constant force); ``steps`` is that of the profiles the model was fitted on.

Saved as ``model.skops`` (loaded with an allow-list of sklearn / numpy types, never arbitrary pickle) and
``config.json`` (name, params, the binary vector, library versions). The same fit writes the same bytes
(:func:`reproducible_skops`), so a retrain that changed nothing registers no new MLflow version and leaves the
stages downstream of the model unchanged for DVC.
"""

from __future__ import annotations

import io as _bytes_io
import json
import os
import zipfile
from pathlib import Path
from typing import Annotated, Literal, Sequence

import numpy as np
from annotated_types import Ge, Gt
from sklearn.neighbors import NearestNeighbors
from sklearn.svm import SVC

from forcelang import io
from forcelang.models import base
from forcelang.phrases import BinaryVector
from forcelang.preprocess import final_impulse
from forcelang.vocab import Phrase

_WEIGHTS = "model.skops"
KNN_METHODS = ("nearest_trials", "phrase_mean")
GAMMAS = ("scale", "auto")  # SVC's named kernel widths; else a number > 0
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


#: The date every member of a written ``model.skops`` carries: the earliest a zip entry can hold, as numpy's ``.npz``.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_SCHEMA = "schema.json"


def reproducible_skops(data: bytes) -> bytes:
    """The skops archive ``data`` (``skops.io.dumps``) rewritten so that equal content gives equal bytes.

    skops names each saved object by its Python ``id()`` (every node's ``__id__`` in ``schema.json``, each array's
    member ``<id>.npy``) and stamps every zip member with the time of the save, so two saves of one fit differ, and two
    fits in two processes always do. Here each distinct id becomes its rank of first appearance in ``schema.json``
    (1, 2, ...: skops memoizes only nonzero ids), arrays are renamed ``<rank>.npy`` to match, the schema keeps its
    key order (a node shared by reference must still come first where skops reads it first), and the members are
    written uncompressed, schema first, then in order of first reference, each with a fixed date and attributes.
    Equal ids stay equal and distinct ones distinct, so shared references load as before, and the types the file
    declares (what :meth:`SVMKNN.load` checks against its allow-list) are unchanged. Members the schema does not name
    by ``file`` (none in what skops writes today) are kept under their names, after the others."""
    with zipfile.ZipFile(_bytes_io.BytesIO(data)) as source:
        schema = json.loads(source.read(_SCHEMA))
        members = {name: source.read(name) for name in source.namelist() if name != _SCHEMA}
    ranks: dict[int, int] = {}
    renamed: dict[str, str] = {}

    def rank(saved: int) -> int:
        return ranks.setdefault(saved, len(ranks) + 1)

    def rename(name: str) -> str:
        if name not in renamed:
            stem, dot, suffix = name.partition(".")
            renamed[name] = f"{rank(int(stem))}{dot}{suffix}" if stem.isdigit() else name
        return renamed[name]

    def walk(node: object) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "__id__" and type(value) is int:
                    node[key] = rank(value)
                elif key == "file" and isinstance(value, str) and value in members:
                    node[key] = rename(value)
                else:
                    walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(schema)
    order = [*renamed, *sorted(set(members) - set(renamed))]
    contents = [(_SCHEMA, json.dumps(schema, indent=2).encode())] + [(renamed.get(n, n), members[n]) for n in order]
    if len({name for name, _ in contents}) != len(contents):  # a kept name equal to a new one: never overwrite
        raise ValueError("model.skops: the archive's member names clash once renumbered")
    out = _bytes_io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as target:
        for name, content in contents:
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.create_system, info.external_attr = 3, 0o644 << 16  # unix, rw-r--r--: not the saving OS's default
            target.writestr(info, content)
    return out.getvalue()


def _fit_slot(x: np.ndarray, y: np.ndarray, *, C: float, gamma: str | float) -> SVC | int:
    classes = np.unique(y)
    if len(classes) == 1:
        return int(classes[0])
    return SVC(C=C, gamma=gamma, kernel="rbf").fit(x, y)


def _predict_slot(model: SVC | int, x: np.ndarray) -> np.ndarray:
    if isinstance(model, int):
        return np.full(len(x), model, dtype=np.int64)
    return model.predict(x).astype(np.int64)


class SVMKNN(base.Translator):
    """RBF SVC per phrase slot on J(T) for force -> phrase; k-NN + linear ramp for phrase -> force."""

    # The hyperparameters as params.yaml's section checks them (forcelang.params_schema), constraints included.
    def __init__(self, *, name: str, phrase_vectors: base.PhraseVectors, C: Annotated[float, Gt(0)],
                 gamma: Literal[GAMMAS] | Annotated[float, Gt(0)], knn: Literal[KNN_METHODS],
                 k: Annotated[int, Ge(1)], ramp: Literal[RAMPS]) -> None:
        if not isinstance(phrase_vectors, BinaryVector):
            raise ValueError(f"{name}: the svm_knn architecture works on the binary phrase vector's label codes; "
                             "declare it under models.binary in params.yaml")
        if int(k) < 1:
            raise ValueError(f"{name}.k must be >= 1, got {k}")
        if knn not in KNN_METHODS:
            raise ValueError(f"{name}.knn must be one of {', '.join(KNN_METHODS)}, got {knn!r}")
        if ramp not in RAMPS:
            raise ValueError(f"{name}.ramp must be one of {', '.join(RAMPS)}, got {ramp!r}")
        self.name, self.phrase_vectors = name, phrase_vectors
        self.params = {"C": float(C), "gamma": gamma, "knn": knn, "k": int(k), "ramp": ramp}

    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "SVMKNN":
        # progress: nothing iterates long enough here to deserve a bar.
        impulse, phrases = base.check_pairs(impulse, phrases)
        x, p, binary = final_impulse(impulse), self.params, self.phrase_vectors
        codes = binary.training_codes(phrases)
        self.modifier_ = _fit_slot(x, codes[:, 0], C=p["C"], gamma=p["gamma"])
        self.direction_ = _fit_slot(x, codes[:, 1], C=p["C"], gamma=p["gamma"])
        if p["knn"] == "nearest_trials":
            self.phrase_codes_, self.phrase_final_ = codes.astype(np.float64), x
        else:
            # k-NN over distinct training phrases, each standing for the mean J(T) of its trials.
            self.phrase_codes_, inverse = np.unique(binary.encode(phrases), axis=0, return_inverse=True)
            inverse = inverse.reshape(-1)
            sums = np.zeros((len(self.phrase_codes_), 3))
            np.add.at(sums, inverse, x)
            self.phrase_final_ = sums / np.bincount(inverse)[:, None]
        self.force_dim_ = impulse.shape[1]
        return self

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        base.check_fitted(self)
        x = final_impulse(base.check_impulse(impulse, force_dim=self.force_dim_))
        codes = np.stack([_predict_slot(self.modifier_, x), _predict_slot(self.direction_, x)], axis=1)
        return self.phrase_vectors.phrases_from_codes(codes)

    def predict_final(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """J(T) (n, 3) of each phrase, by the ``knn`` method."""
        base.check_fitted(self)
        k, binary = self.params["k"], self.phrase_vectors
        if self.params["knn"] == "nearest_trials":
            neighbours = NearestNeighbors(n_neighbors=min(k, len(self.phrase_codes_)))
            neighbours.fit(self.phrase_codes_)
            _, idx = neighbours.kneighbors(binary.codes(phrases).astype(np.float64))
            return self.phrase_final_[idx].mean(axis=1)
        codes = binary.encode(phrases).astype(np.float64)
        ref = self.phrase_codes_.astype(np.float64)
        # Squared distance of one-hot codes = 2 x number of differing slots, so it is exact in float.
        d2 = (codes**2).sum(1)[:, None] + (ref**2).sum(1)[None, :] - 2.0 * codes @ ref.T
        kth = np.sort(d2, axis=1)[:, min(k, len(ref)) - 1]
        chosen = d2 <= kth[:, None]
        return (chosen @ self.phrase_final_) / chosen.sum(1, keepdims=True)

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        base.check_fitted(self)
        steps = self.force_dim_ // 3
        if self.params["ramp"] == "linspace":
            ramp = np.linspace(0.0, 1.0, steps)
        else:
            ramp = np.arange(1, steps + 1, dtype=np.float64) / steps
        profiles = self.predict_final(phrases)[:, :, None] * ramp[None, None, :]
        return profiles.reshape(len(profiles), 3 * steps).astype(np.float32)

    # ---- files
    def save(self, path: str | os.PathLike) -> None:
        base.check_fitted(self)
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
            tmp.write_bytes(reproducible_skops(skops.io.dumps(state)))
        base.save_config(self, folder, architecture="svm_knn", params=self.params, force_dim=self.force_dim_)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SVMKNN":
        folder = Path(path)
        config = base.read_config(folder)
        weights = folder / _WEIGHTS
        import skops.io

        untrusted = skops.io.get_untrusted_types(file=weights)
        refused = sorted(set(untrusted) - _TRUSTED_TYPES)
        if refused:
            raise ValueError(f"{weights}: refusing to load types outside the SVM_KNN allow-list: {refused}")
        state = skops.io.load(weights, trusted=untrusted)
        model = cls(name=config["name"], phrase_vectors=base.load_phrase_vectors(folder, config), **config["params"])
        model.modifier_ = state["modifier"]
        model.direction_ = state["direction"]
        model.phrase_codes_ = state["phrase_codes"]
        model.phrase_final_ = state["phrase_final"]
        model.force_dim_ = int(config["force_dim"])
        return model


MODEL = SVMKNN  # the translator ``architecture: svm_knn`` names in params.yaml's ``models``

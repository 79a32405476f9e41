"""AXIS_X (architecture ``axis``): a translator beyond the paper that reads a direction as its axes and decodes by
minimum Bayes risk (docs/variants.md, "AXIS_X"; results: docs/results-digitized/beyond-the-paper.md).

It uses two pieces of knowledge the paper's five models do not have, named here because the results name them too:

- **the axis convention** (docs/method.md §1: +x right, +y forward, +z up): a direction is the sum of its words'
  unit vectors, so ``forward-left`` is built from what ``forward`` and ``left`` look like (``direction_code: axes``);
- **the words' meaning**, as the SBERT phrase table gives it: how alike two modifiers or two directions read.

phrase -> force: ridge regression (``alpha``) of the impulse profile on the phrase's features

    h(direction) ⊗ [1, c(modifier)]

``h`` is the direction's unit vector split into six non-negative half-axes (+x, +y, +z, -x, -y, -z)
(``direction_code: axes``), a one-hot over the training directions (``labels``, the binary models' view); ``both`` adds to the axes' features a one-hot
over the training directions, so a trained direction also gets its own offset and an unseen one is built from its
axes alone. ``c`` is a one-hot over the training modifiers. A modifier no training trial has (held out) is read as the training modifiers it resembles:
``c`` is the softmax of its SBERT similarity to each of them at temperature ``modifier_temperature``
(``unseen_modifier: similar``; ``none`` gives it no modifier at all). With the axes, a direction no training trial
has is still built from its half-axes. ``profile_fit: split`` fits a second ridge to the profiles divided by their
|J(T)|, so that every trial weighs the same in the direction and shape, and scales its prediction to the size the
first predicts (``joint``: the first alone; the raw fit weighs strong pushes most).

force -> phrase: the modifier from a multinomial logistic regression (``C``) on the profile's shape (the log of
|J(T)| and of the peak force, when the peak comes, and |J(t)| and |F(t)| at 16 instants, each relative to its end or
peak); the direction from the cosine of J(T) with each MVV direction's unit vector, as a softmax at temperature
``direction_temperature`` (``axes``), or from a logistic regression on J(T) / |J(T)| over the training directions
(``labels``; ``axes`` and ``both`` use the geometry). The modifier's logits are divided by
``posterior_temperature`` first: above 1 the posterior is flatter, and minimum Bayes risk leans further toward a
word that is close to several likely ones. ``decode: mbr`` then picks, among every MVV word of the slot (held-out words included), the one with
the highest expected SBERT similarity to the word under that posterior; ``argmax`` picks the most probable
training word. The similarities come from the model's phrase table: two modifiers' is the mean cosine of
"Move {m1} {d}." and "Move {m2} {d}." over the 18 directions, two directions' that of "Move {d1}." and "Move {d2}.".

Fits are closed-form or convex (scikit-learn's ``Ridge`` and ``LogisticRegression`` with lbfgs), so a fit takes
well under a second and needs no seed. Saved as ``config.json`` and ``state.npz`` (plain arrays, no pickle);
predictions are computed from those arrays, so a loaded model predicts exactly what the saved one did.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal, Sequence

from annotated_types import Gt

import numpy as np
from sklearn.linear_model import LogisticRegression, Ridge

from forcelang import io, vocab
from forcelang.models import base
from forcelang.phrases import PhraseTable
from forcelang.preprocess import final_impulse
from forcelang.vocab import Phrase

_STATE = "state.npz"
DIRECTION_CODES = ("axes", "labels", "both")
PROFILE_FITS = ("joint", "split")
DECODES = ("mbr", "argmax")
UNSEEN_MODIFIERS = ("similar", "none")
#: Every word a slot may be decoded to: the empty modifier and the 12 modifiers; the 18 directions.
MODIFIER_WORDS: tuple[str, ...] = ("",) + vocab.MODIFIERS
DIRECTION_WORDS: tuple[str, ...] = vocab.DIRECTIONS
#: Instants at which the shape features sample a profile, whatever its number of steps.
_SHAPE_POINTS = 16
#: |J(T)| below this (training units) has no direction: such a profile is described as the empty phrase.
_ZERO = 1e-9


def half_axes(direction: str) -> np.ndarray:
    """The direction's unit vector as six non-negative half-axis weights (+x, +y, +z, -x, -y, -z)."""
    v = vocab.direction_vector(direction)
    return np.concatenate([np.maximum(v, 0.0), np.maximum(-v, 0.0)])


def shape_features(impulse: np.ndarray) -> np.ndarray:
    """(n, 35) features of the profiles' magnitude and timing, independent of the number of steps: log |J(T)|,
    log of the peak |F|, the peak's instant (fraction of the trial), and |J(t)| / |J(T)| and |F(t)| / peak at
    :data:`_SHAPE_POINTS` instants (F is the step-to-step difference of J)."""
    j = np.asarray(impulse, dtype=np.float64).reshape(len(impulse), 3, -1)
    steps = j.shape[2]
    at = np.linspace(0, steps - 1, _SHAPE_POINTS).round().astype(int)
    magnitude = np.linalg.norm(j, axis=1)
    end = magnitude[:, -1:] + _ZERO
    force = np.linalg.norm(np.diff(j, axis=2, prepend=0.0), axis=1)
    peak = force.max(axis=1, keepdims=True) + _ZERO
    when = force.argmax(axis=1)[:, None] / steps
    return np.hstack([np.log(end), np.log(peak), when, (magnitude / end)[:, at], (force / peak)[:, at]])


def word_similarities(table: PhraseTable) -> tuple[np.ndarray, np.ndarray]:
    """SBERT similarity of every pair of modifier words (13 x 13, :data:`MODIFIER_WORDS`) and of direction words
    (18 x 18, :data:`DIRECTION_WORDS`), from the MVV rows of ``table``; a word's similarity to itself is 1."""
    phrases = list(vocab.MVV_PHRASES)
    vectors = np.asarray(table.vectors_for(phrases), dtype=np.float64)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    row = {p: i for i, p in enumerate(phrases)}
    by_direction = np.stack([vectors[[row[(m, d)] for m in MODIFIER_WORDS]] for d in DIRECTION_WORDS])
    modifiers = np.einsum("dik,djk->ij", by_direction, by_direction) / len(DIRECTION_WORDS)
    bare = vectors[[row[("", d)] for d in DIRECTION_WORDS]]
    directions = bare @ bare.T
    np.fill_diagonal(modifiers, 1.0)
    np.fill_diagonal(directions, 1.0)
    return modifiers, directions


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def _fit_classes(x: np.ndarray, labels: Sequence[str], words: Sequence[str], C: float) -> dict[str, np.ndarray]:
    """A standardized multinomial logistic regression as plain arrays: ``mean``, ``scale``, ``coef`` (k, f),
    ``intercept`` (k,) and ``classes`` (k indices into ``words``). One class seen: a constant."""
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale[scale == 0] = 1.0
    classes = sorted({words.index(w) for w in labels})
    if len(classes) == 1:
        coef, intercept = np.zeros((1, x.shape[1])), np.zeros(1)
    else:
        fitted = LogisticRegression(C=C, max_iter=5000).fit((x - mean) / scale, [words.index(w) for w in labels])
        coef, intercept = fitted.coef_, fitted.intercept_
        if len(classes) == 2:  # scikit-learn's binary form: one row for class 1
            coef, intercept = np.vstack([-coef / 2, coef / 2]), np.array([-intercept[0] / 2, intercept[0] / 2])
    return {"mean": mean, "scale": scale, "coef": coef, "intercept": intercept, "classes": np.array(classes)}


def _class_posterior(state: dict[str, np.ndarray], x: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """The classes' probabilities, their logits divided by ``temperature`` (> 1 flattens them)."""
    return _softmax((((x - state["mean"]) / state["scale"]) @ state["coef"].T + state["intercept"]) / temperature)


class AxisTranslator(base.Translator):
    """Ridge regression on axis x modifier features for phrase -> force; a shape classifier and the geometry of
    J(T), decoded by minimum Bayes risk, for force -> phrase."""

    def __init__(self, *, name: str, phrase_vectors: base.PhraseVectors, direction_code: Literal[DIRECTION_CODES],
                 decode: Literal[DECODES], unseen_modifier: Literal[UNSEEN_MODIFIERS],
                 profile_fit: Literal[PROFILE_FITS], alpha: Annotated[float, Gt(0)], C: Annotated[float, Gt(0)],
                 modifier_temperature: Annotated[float, Gt(0)], direction_temperature: Annotated[float, Gt(0)],
                 posterior_temperature: Annotated[float, Gt(0)]) -> None:
        self.name, self.phrase_vectors = name, phrase_vectors
        self.params = {"direction_code": direction_code, "decode": decode, "unseen_modifier": unseen_modifier,
                       "profile_fit": profile_fit, "alpha": alpha, "C": C, "modifier_temperature": modifier_temperature,
                       "direction_temperature": direction_temperature,
                       "posterior_temperature": posterior_temperature}

    def _check_params(self) -> None:
        p, name = self.params, self.name
        if not isinstance(self.phrase_vectors, PhraseTable):
            raise ValueError(f"{name}: the axis architecture reads word similarities from the SBERT phrase table; "
                             "declare it under models.sbert in params.yaml")
        for key, allowed in (("direction_code", DIRECTION_CODES), ("decode", DECODES),
                             ("unseen_modifier", UNSEEN_MODIFIERS), ("profile_fit", PROFILE_FITS)):
            if p[key] not in allowed:
                raise ValueError(f"{name}.{key} must be one of {', '.join(allowed)}, got {p[key]!r}")
        for key in ("alpha", "C", "modifier_temperature", "direction_temperature", "posterior_temperature"):
            if not isinstance(p[key], (int, float)) or isinstance(p[key], bool) or not p[key] > 0:
                raise ValueError(f"{name}.{key} must be a number > 0, got {p[key]!r}")

    # ---- phrase features
    def _modifier_code(self, modifier: str) -> np.ndarray:
        seen = self.modifiers_
        code = np.zeros(len(seen))
        if modifier in seen:
            code[seen.index(modifier)] = 1.0
        elif self.params["unseen_modifier"] == "similar":
            row = self.modifier_similarity_[MODIFIER_WORDS.index(modifier)]
            code = _softmax(row[[MODIFIER_WORDS.index(m) for m in seen]][None, :]
                            / self.params["modifier_temperature"])[0]
        return code

    def _labels(self, direction: str) -> np.ndarray:
        return np.array([1.0 if direction == d else 0.0 for d in self.directions_])

    def _check_phrases(self, phrases: Sequence[Phrase]) -> None:
        for modifier, direction in phrases:
            if modifier not in MODIFIER_WORDS or direction not in DIRECTION_WORDS + ("",):
                raise ValueError(f"{self.name}: phrase {(modifier, direction)!r} is not an MVV phrase")

    def _features(self, phrases: Sequence[Phrase]) -> np.ndarray:
        self._check_phrases(phrases)
        code = self.params["direction_code"]
        rows = []
        for m, d in phrases:
            modifier = np.concatenate([[1.0], self._modifier_code(m)])
            direction = self._labels(d) if code == "labels" else half_axes(d)
            rows.append(np.outer(direction, modifier).ravel())
            if code == "both":  # each trained direction's own offset, beside its axes
                rows[-1] = np.concatenate([rows[-1], self._labels(d)])
        return np.array(rows).reshape(len(phrases), -1)

    # ---- fit and translate
    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "AxisTranslator":
        # progress: a fit takes well under a second.
        self._check_params()
        impulse, phrases = base.check_pairs(impulse, phrases)
        self._check_phrases(phrases)
        p = self.params
        self.modifier_similarity_, self.direction_similarity_ = word_similarities(self.phrase_vectors)
        self.modifiers_ = sorted({m for m, _ in phrases}, key=MODIFIER_WORDS.index)
        self.directions_ = sorted({d for _, d in phrases if d}, key=DIRECTION_WORDS.index)
        x = impulse.astype(np.float64)
        features = self._features(phrases)
        self.weights_ = self._ridge(features, x)
        if p["profile_fit"] == "split":
            size = np.maximum(np.linalg.norm(final_impulse(x), axis=1, keepdims=True), _ZERO)
            self.unit_weights_ = self._ridge(features, x / size)
        self.modifier_classes_ = _fit_classes(shape_features(x), [m for m, _ in phrases], MODIFIER_WORDS, p["C"])
        if p["direction_code"] == "labels":
            directed = [i for i, (_, d) in enumerate(phrases) if d]
            unit = self._unit_final(x[directed])
            self.direction_classes_ = _fit_classes(unit, [phrases[i][1] for i in directed], DIRECTION_WORDS, p["C"])
        self.force_dim_ = impulse.shape[1]
        return self

    def _ridge(self, features: np.ndarray, target: np.ndarray) -> np.ndarray:
        return Ridge(alpha=float(self.params["alpha"]), fit_intercept=False).fit(features, target).coef_.T

    @staticmethod
    def _unit_final(impulse: np.ndarray) -> np.ndarray:
        final = final_impulse(impulse)
        return final / np.maximum(np.linalg.norm(final, axis=1, keepdims=True), _ZERO)

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        base.check_fitted(self)
        features = self._features([tuple(p) for p in phrases])
        profiles = features @ self.weights_
        if self.params["profile_fit"] == "split":
            # the shape and direction of the profiles fitted at unit size, scaled to the size the raw fit predicts
            unit = features @ self.unit_weights_
            size = np.linalg.norm(final_impulse(profiles), axis=1, keepdims=True)
            profiles = unit * size / np.maximum(np.linalg.norm(final_impulse(unit), axis=1, keepdims=True), _ZERO)
        return profiles.astype(np.float32)

    def _decode(self, posterior: np.ndarray, classes: np.ndarray, similarity: np.ndarray,
                words: Sequence[str]) -> list[str]:
        """Each row's word: the most probable class (``argmax``), or the word of the slot with the highest expected
        similarity under ``posterior`` over ``classes`` (``mbr``)."""
        if self.params["decode"] == "argmax":
            return [words[classes[i]] for i in posterior.argmax(axis=1)]
        return [words[i] for i in (posterior @ similarity[classes]).argmax(axis=1)]

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        base.check_fitted(self)
        x = base.check_impulse(impulse, force_dim=self.force_dim_).astype(np.float64)
        state = self.modifier_classes_
        posterior = _class_posterior(state, shape_features(x), self.params["posterior_temperature"])
        modifiers = self._decode(posterior, state["classes"],
                                 self.modifier_similarity_, MODIFIER_WORDS)
        unit = self._unit_final(x)
        if self.params["direction_code"] != "labels":
            vectors = np.array([vocab.direction_vector(d) for d in DIRECTION_WORDS])
            posterior = _softmax(unit @ vectors.T / self.params["direction_temperature"])
            classes = np.arange(len(DIRECTION_WORDS))
        else:
            classes = self.direction_classes_["classes"]
            posterior = _class_posterior(self.direction_classes_, unit)
        directions = self._decode(posterior, classes, self.direction_similarity_, DIRECTION_WORDS)
        still = np.linalg.norm(final_impulse(x), axis=1) < _ZERO
        return [("", "") if s else (m, d) for m, d, s in zip(modifiers, directions, still)]

    # ---- files
    def save(self, path: str | os.PathLike) -> None:
        base.check_fitted(self)
        folder = Path(path)
        folder.mkdir(parents=True, exist_ok=True)
        arrays = {"weights": self.weights_, **({"unit_weights": self.unit_weights_}
                                               if self.params["profile_fit"] == "split" else {}), "modifier_similarity": self.modifier_similarity_,
                  "direction_similarity": self.direction_similarity_,
                  **{f"modifier_{k}": v for k, v in self.modifier_classes_.items()}}
        if self.params["direction_code"] == "labels":
            arrays.update({f"direction_{k}": v for k, v in self.direction_classes_.items()})
        io.save_npz(folder / _STATE, **arrays)
        base.save_config(self, folder, architecture="axis", params=self.params, force_dim=self.force_dim_,
                         modifiers=self.modifiers_, directions=self.directions_)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "AxisTranslator":
        folder = Path(path)
        config = base.read_config(folder)
        state = io.load_npz(folder / _STATE)
        model = cls(name=config["name"], phrase_vectors=base.load_phrase_vectors(folder, config), **config["params"])
        model._check_params()
        model.weights_ = state["weights"]
        if config["params"]["profile_fit"] == "split":
            model.unit_weights_ = state["unit_weights"]
        model.modifier_similarity_ = state["modifier_similarity"]
        model.direction_similarity_ = state["direction_similarity"]
        model.modifier_classes_ = {k: state[f"modifier_{k}"] for k in ("mean", "scale", "coef", "intercept", "classes")}
        if config["params"]["direction_code"] == "labels":
            model.direction_classes_ = {k: state[f"direction_{k}"]
                                        for k in ("mean", "scale", "coef", "intercept", "classes")}
        model.modifiers_, model.directions_ = list(config["modifiers"]), list(config["directions"])
        model.force_dim_ = int(config["force_dim"])
        return model


MODEL = AxisTranslator  # the translator ``architecture: axis`` names in params.yaml's ``models``

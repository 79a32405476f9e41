"""The five evaluation metrics of docs/method.md §6 and the metric word table.

Where it sits: the ``embed_words`` stage encodes ``forcelang.phrases.metric_words()`` once with the metric encoder
(``metrics.sbert_model``) into ``data/processed/word_embeddings.npz``; :class:`WordTable` reads it back, and
``forcelang.evaluate`` scores every test trial with :func:`score` by table lookups, never one SBERT call per trial.

All impulses given to these functions are in newton-seconds (the evaluation maps scaled predictions back with the
test trial's own participant scale before scoring):

- FPAcc: mean squared error over all 3 x steps values [Jx, Jy, Jz] (768 at ``preprocess.steps: 256``; lower is
  better);
- FDAcc: cosine of the final impulses J(T) (each axis's last step), 0 where either norm is below
  :data:`ZERO_IMPULSE_TOL`;
- ModSim / DirSim: cosine of the metric encoder's vectors of the predicted and true modifier / direction text
  (``vocab.direction_text`` with the table's ``metrics.direction_join``: "left up" as the authors' code, or
  "left and up"); identical words score exactly 1.0;
- PhraseSim = (ModSim + DirSim) / 2.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from forcelang import io, vocab
from forcelang.phrases import table_rows
from forcelang.preprocess import final_impulse
from forcelang.vocab import Phrase

METRICS: tuple[str, ...] = ("FPAcc", "FDAcc", "ModSim", "DirSim", "PhraseSim")
LOWER_IS_BETTER: frozenset[str] = frozenset({"FPAcc"})
#: A final impulse with Euclidean norm below this (N·s) counts as zero: its direction is undefined, FDAcc = 0.
#: Real pushes end at 1e-2 .. 1e1 N·s, float32 round-off of a zero profile stays far below 1e-9.
ZERO_IMPULSE_TOL = 1e-9


class WordTable:
    """Metric-encoder vectors of the metric vocabulary, looked up by word (``""`` included)."""

    def __init__(
        self, *, words: Sequence[str], vectors: np.ndarray, model: str, join: str = vocab.DEFAULT_JOIN
    ) -> None:
        words = [str(w) for w in words]
        vectors = np.asarray(vectors, dtype=np.float64)
        if vectors.ndim != 2 or len(vectors) != len(words):
            raise ValueError(f"word table: {len(words)} words but vectors of shape {vectors.shape} (expected (k, D))")
        if len(set(words)) != len(words):
            raise ValueError("word table: duplicate words")
        norms = np.linalg.norm(vectors, axis=1, keepdims=True)
        self._unit = np.divide(vectors, norms, out=np.zeros_like(vectors), where=norms > 0)
        self._row = {w: i for i, w in enumerate(words)}
        self.words = words
        self.model = str(model)
        vocab.direction_text("", join)  # rejects an unknown join
        self.join = join

    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> "WordTable":
        arrays = io.load_npz(path)
        missing = [k for k in ("word", "vector", "model") if k not in arrays]
        if missing:
            raise ValueError(f"{Path(path)}: missing arrays {missing} (expected the embed_words stage's layout)")
        # tables written before the join was a param held "left and up"
        join = str(arrays["direction_join"]) if "direction_join" in arrays else "and"
        return cls(words=arrays["word"].tolist(), vectors=arrays["vector"], model=str(arrays["model"]), join=join)

    def _rows(self, words: Sequence[str]) -> np.ndarray:
        return table_rows(self._row, words, missing=lambda i, word: (
            f"word {i} {word!r} is not in the metric word table (model {self.model!r}; expected '' or an MVV "
            f"modifier or a direction text like {vocab.direction_text('left-up', self.join)!r})"))

    def vector(self, word: str) -> np.ndarray:
        """Unit vector of one word or direction label (KeyError naming the word when it is not in the table)."""
        return self._unit[self._rows([vocab.word_text(word, self.join)])[0]].copy()

    def similarity(self, pred: Sequence[str], true: Sequence[str]) -> np.ndarray:
        """Cosine (n,) of each predicted word to its true word; identical words are set to exactly 1.0.

        Words are modifiers, direction labels (``"left-up"``, looked up as their text) or ``""``."""
        if len(pred) != len(true):
            raise ValueError(f"{len(pred)} predicted words but {len(true)} true words")
        a = self._unit[self._rows([vocab.word_text(w, self.join) for w in pred])]
        b = self._unit[self._rows([vocab.word_text(w, self.join) for w in true])]
        sim = np.einsum("ij,ij->i", a, b)
        sim[np.array([p == t for p, t in zip(pred, true)], dtype=bool)] = 1.0
        return sim


def _check_pair(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    if pred.shape != true.shape or pred.ndim != 2 or pred.shape[1] % 3:
        raise ValueError(
            f"predicted {pred.shape} and true {true.shape} impulses must both have shape (n, 3 * steps)"
        )
    return pred, true


def fpacc(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """MSE (n,) over all 3 x steps impulse values, N·s²."""
    pred, true = _check_pair(pred, true)
    return np.mean((pred - true) ** 2, axis=1)


def fdacc(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Cosine (n,) of predicted and true J(T); 0 where either norm is below :data:`ZERO_IMPULSE_TOL`."""
    pred, true = _check_pair(pred, true)
    a, b = final_impulse(pred), final_impulse(true)
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    ok = (na >= ZERO_IMPULSE_TOL) & (nb >= ZERO_IMPULSE_TOL)
    out = np.zeros(len(a))
    out[ok] = np.einsum("ij,ij->i", a[ok], b[ok]) / (na[ok] * nb[ok])
    return np.clip(out, -1.0, 1.0)


def modsim(pred_modifiers: Sequence[str], true_modifiers: Sequence[str], table: WordTable) -> np.ndarray:
    return table.similarity(list(pred_modifiers), list(true_modifiers))


def dirsim(pred_directions: Sequence[str], true_directions: Sequence[str], table: WordTable) -> np.ndarray:
    """DirSim on direction texts: ``"left-up"`` is looked up as the table renders it ("left up" by default)."""
    return table.similarity(list(pred_directions), list(true_directions))


def phrasesim(mod: np.ndarray, dir_: np.ndarray) -> np.ndarray:
    return (np.asarray(mod) + np.asarray(dir_)) / 2.0


def score(
    *,
    pred_impulse: np.ndarray,
    true_impulse: np.ndarray,
    pred_phrases: Sequence[Phrase],
    true_phrases: Sequence[Phrase],
    table: WordTable,
) -> pd.DataFrame:
    """One row per test trial with the five :data:`METRICS` (impulses in N·s; phrase->force prediction of the
    true phrase vs the true impulse, force->phrase prediction of the true impulse vs the true phrase)."""
    if len(pred_phrases) != len(true_phrases) or len(pred_phrases) != len(true_impulse):
        raise ValueError(
            f"{len(true_impulse)} trials, {len(pred_phrases)} predicted and {len(true_phrases)} true phrases"
        )
    mod = modsim([m for m, _ in pred_phrases], [m for m, _ in true_phrases], table)
    dir_ = dirsim([d for _, d in pred_phrases], [d for _, d in true_phrases], table)
    return pd.DataFrame(
        {
            "FPAcc": fpacc(pred_impulse, true_impulse),
            "FDAcc": fdacc(pred_impulse, true_impulse),
            "ModSim": mod,
            "DirSim": dir_,
            "PhraseSim": phrasesim(mod, dir_),
        }
    )

"""Phrase encodings (SPEC §4): the 62-d binary phrase vector, the SBERT phrase table, and open-vocabulary mapping.

Where it sits: the ``embed`` stage builds a :class:`PhraseTable` once (SBERT vectors of the 235 MVV phrases and of
every free-text phrase of the data set) and writes ``data/processed/phrase_embeddings.npz``; the models read it back
with :meth:`PhraseTable.from_npz` and never load SBERT to encode training phrases again. The binary models use
:func:`binary_encode` / :func:`binary_decode` / :func:`slot_targets`; the ``*_S`` models decode with
:meth:`PhraseTable.nearest`; ``translate`` maps arbitrary text with :func:`open_vocabulary`.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import pandas as pd

from forcelang import io, sbert, vocab
from forcelang.vocab import Phrase

if TYPE_CHECKING:
    from sentence_transformers import SentenceTransformer

SLOT = vocab.SLOT_SIZE  # 31
BINARY_DIM = 2 * SLOT  # 62

#: Indices (within a 31-slot) of the words valid in each slot: null + modifiers, null + directions.
VALID_MODIFIER_IDX = np.array([0] + [vocab.MODIFIER_SLOT.index(m) for m in vocab.MODIFIERS], dtype=np.int64)
VALID_DIRECTION_IDX = np.array([0] + [vocab.DIRECTION_SLOT.index(d) for d in vocab.DIRECTIONS], dtype=np.int64)

_MODIFIER_INDEX = {vocab.MODIFIER_SLOT[i]: int(i) for i in VALID_MODIFIER_IDX}
_DIRECTION_INDEX = {vocab.DIRECTION_SLOT[i]: int(i) for i in VALID_DIRECTION_IDX}
_MVV_INDEX = {p: i for i, p in enumerate(vocab.MVV_PHRASES)}
_EPS = 1e-12


# ---------------------------------------------------------------- binary phrase vector
def slot_targets(phrases: Sequence[Phrase]) -> tuple[np.ndarray, np.ndarray]:
    """Class indices within each 31-word slot (int64, shape (n,)): the cross-entropy targets of the binary models.

    Raises ``ValueError`` naming the phrase when a word is not valid for its slot.
    """
    mods = np.empty(len(phrases), dtype=np.int64)
    dirs = np.empty(len(phrases), dtype=np.int64)
    for i, (modifier, direction) in enumerate(phrases):
        try:
            mods[i] = _MODIFIER_INDEX[modifier]
        except KeyError:
            raise ValueError(
                f"phrase {i} {(modifier, direction)!r}: modifier {modifier!r} is not '' or one of {', '.join(vocab.MODIFIERS)}"
            ) from None
        try:
            dirs[i] = _DIRECTION_INDEX[direction]
        except KeyError:
            raise ValueError(
                f"phrase {i} {(modifier, direction)!r}: direction {direction!r} is not '' or one of {', '.join(vocab.DIRECTIONS)}"
            ) from None
    return mods, dirs


def binary_encode(phrases: Sequence[Phrase]) -> np.ndarray:
    """One-hot binary phrase vectors, float32 (n, 62): slot 1 = modifier (or null), slot 2 = direction (or null)."""
    mods, dirs = slot_targets(phrases)
    out = np.zeros((len(phrases), BINARY_DIM), dtype=np.float32)
    rows = np.arange(len(phrases))
    out[rows, mods] = 1.0
    out[rows, SLOT + dirs] = 1.0
    return out


def binary_decode(scores: np.ndarray) -> list[Phrase]:
    """Phrases from (n, 62) scores (logits, probabilities or one-hots): argmax of each slot over its valid words."""
    scores = np.asarray(scores)
    if scores.ndim != 2 or scores.shape[1] != BINARY_DIM:
        raise ValueError(f"binary phrase scores must have shape (n, {BINARY_DIM}), got {scores.shape}")
    mod_idx = VALID_MODIFIER_IDX[np.argmax(scores[:, VALID_MODIFIER_IDX], axis=1)]
    dir_idx = VALID_DIRECTION_IDX[np.argmax(scores[:, SLOT + VALID_DIRECTION_IDX], axis=1)]
    return [(vocab.MODIFIER_SLOT[m], vocab.DIRECTION_SLOT[d]) for m, d in zip(mod_idx, dir_idx)]


# ---------------------------------------------------------------- SBERT phrase table
def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    an = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), _EPS)
    bn = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), _EPS)
    return an @ bn.T


class PhraseTable:
    """SBERT vectors of the 235 MVV phrases (keyed by phrase) and of extra free texts (keyed by text).

    Row ``i`` is ``phrases[i]`` rendered as ``texts[i]``; a row is an MVV row when its text is the MVV rendering
    (``vocab.phrase_text``) of an MVV phrase. Every MVV phrase must have exactly one MVV row; other rows are the
    free-text phrases of the data set, labelled with their (modifier, direction).
    """

    def __init__(
        self,
        *,
        phrases: Sequence[Phrase],
        vectors: np.ndarray,
        model: str,
        texts: Sequence[str] | None = None,
    ) -> None:
        phrases = [(str(m), str(d)) for m, d in phrases]
        vectors = np.asarray(vectors, dtype=np.float32)
        texts = [vocab.phrase_text(*p) for p in phrases] if texts is None else [str(t) for t in texts]
        if vectors.ndim != 2 or len(vectors) != len(phrases) or len(texts) != len(phrases):
            raise ValueError(
                f"phrase table: {len(phrases)} phrases, {len(texts)} texts and vectors of shape {vectors.shape} "
                "must agree (vectors (k, D))"
            )
        duplicates = sorted(t for t, count in Counter(texts).items() if count > 1)
        if duplicates:
            raise ValueError(f"phrase table: duplicate texts {duplicates[:5]!r}")
        self._phrases = phrases
        self._texts = texts
        self._vectors = vectors
        self._model = str(model)
        self._text_row = {t: i for i, t in enumerate(texts)}
        self._is_mvv = np.array(
            [p in _MVV_INDEX and t == vocab.phrase_text(*p) for p, t in zip(phrases, texts)], dtype=bool
        )
        mvv_rows = {phrases[i]: i for i in np.flatnonzero(self._is_mvv)}
        missing = [p for p in vocab.MVV_PHRASES if p not in mvv_rows]
        if missing:
            raise ValueError(
                f"phrase table lacks {len(missing)} of the 235 MVV phrases (rendered with vocab.phrase_text), "
                f"e.g. {missing[:3]!r}"
            )
        self._mvv_rows = np.array([mvv_rows[p] for p in vocab.MVV_PHRASES], dtype=np.int64)

    # ---- views
    @property
    def dim(self) -> int:
        return int(self._vectors.shape[1])

    @property
    def model(self) -> str:
        return self._model

    @property
    def phrases(self) -> list[Phrase]:
        return list(self._phrases)

    @property
    def texts(self) -> list[str]:
        return list(self._texts)

    @property
    def vectors(self) -> np.ndarray:
        return self._vectors

    @property
    def is_mvv(self) -> np.ndarray:
        return self._is_mvv.copy()

    @property
    def mvv_vectors(self) -> np.ndarray:
        """(235, D) vectors in ``vocab.MVV_PHRASES`` order: the decoding candidates."""
        return self._vectors[self._mvv_rows]

    # ---- lookups
    def vectors_for(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """(n, D) vectors of MVV phrases by label (the MVV rendering of each phrase)."""
        rows = np.empty(len(phrases), dtype=np.int64)
        for i, phrase in enumerate(phrases):
            j = _MVV_INDEX.get(tuple(phrase))
            if j is None:
                raise KeyError(
                    f"phrase {i} {tuple(phrase)!r} is not an MVV phrase of the table (model {self._model!r}); "
                    "modifier must be '' or an MVV modifier and direction an MVV direction, or both ''"
                )
            rows[i] = self._mvv_rows[j]
        return self._vectors[rows]

    def vectors_for_texts(self, texts: Sequence[str]) -> np.ndarray:
        """(n, D) vectors of texts in the table (MVV renderings or free-text phrases of the data set)."""
        rows = np.empty(len(texts), dtype=np.int64)
        for i, text in enumerate(texts):
            j = self._text_row.get(text)
            if j is None:
                raise KeyError(
                    f"text {i} {text!r} is not in the phrase table (model {self._model!r}); "
                    "rerun the embed stage on a data set that contains it"
                )
            rows[i] = j
        return self._vectors[rows]

    def similarities(self, vectors: np.ndarray) -> np.ndarray:
        """Cosine similarity (n, 235) of each vector to each MVV phrase, in ``vocab.MVV_PHRASES`` order."""
        vectors = np.asarray(vectors)
        if vectors.ndim != 2 or vectors.shape[1] != self.dim:
            raise ValueError(f"vectors must have shape (n, {self.dim}) for model {self._model!r}, got {vectors.shape}")
        return _cosine(vectors, self.mvv_vectors)

    def nearest(self, vectors: np.ndarray) -> list[Phrase]:
        """The MVV phrase of highest cosine similarity to each vector."""
        best = np.argmax(self.similarities(vectors), axis=1)
        return [vocab.MVV_PHRASES[i] for i in best]

    # ---- files
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The ``phrase_embeddings.npz`` layout (docs/architecture.md)."""
        return {
            "text": np.array(self._texts, dtype=str),
            "modifier": np.array([m for m, _ in self._phrases], dtype=str),
            "direction": np.array([d for _, d in self._phrases], dtype=str),
            "is_mvv": self._is_mvv.copy(),
            "vector": self._vectors,
            "model": np.array(self._model),
        }

    def save_npz(self, path: str | os.PathLike) -> None:
        io.save_npz(path, **self.to_arrays())

    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> "PhraseTable":
        arrays = io.load_npz(path)
        missing = [k for k in ("text", "modifier", "direction", "vector", "model") if k not in arrays]
        if missing:
            raise ValueError(f"{Path(path)}: missing arrays {missing} (expected the embed stage's layout)")
        try:
            return cls(
                phrases=list(zip(arrays["modifier"].tolist(), arrays["direction"].tolist())),
                vectors=arrays["vector"],
                model=str(arrays["model"]),
                texts=arrays["text"].tolist(),
            )
        except ValueError as err:
            raise ValueError(f"{Path(path)}: {err}") from None

    @classmethod
    def encode(
        cls,
        encoder: "SentenceTransformer",
        *,
        extra_texts: Sequence[tuple[str, Phrase]] | Sequence[str] = (),
        model: str | None = None,
        batch_size: int = 64,
    ) -> "PhraseTable":
        """Encode the 235 MVV phrases, then every extra text not already among them, in one pass.

        ``extra_texts`` holds ``(text, (modifier, direction))`` pairs (free-text phrases with their labels) or
        bare texts (labelled ``("", "")``). ``model`` is recorded (default: the encoder's own name).
        """
        texts = [vocab.phrase_text(*p) for p in vocab.MVV_PHRASES]
        phrases = list(vocab.MVV_PHRASES)
        seen = set(texts)
        for item in extra_texts:
            text, phrase = (item, ("", "")) if isinstance(item, str) else (item[0], tuple(item[1]))
            if text not in seen:
                seen.add(text)
                texts.append(text)
                phrases.append(phrase)
        vectors = sbert.encode(encoder, texts, batch_size=batch_size)
        name = model if model is not None else sbert.encoder_name(encoder)
        return cls(phrases=phrases, vectors=vectors, model=name, texts=texts)


def dataset_phrases(index: pd.DataFrame, *, source: str = "index") -> list[tuple[str, Phrase]]:
    """Distinct free-text ``phrase`` values of a trial index with their ``(modifier, direction)`` labels, in order
    of first appearance, then the rendering (``vocab.phrase_text``) of every label outside the MVV (a modifier
    with no direction), so each training label has a vector. A text labelled two ways is an error naming both rows."""
    missing = [c for c in ("phrase", "modifier", "direction") if c not in index.columns]
    if missing:
        raise ValueError(f"{source}: missing columns {missing} (expected phrase, modifier, direction)")
    first: dict[str, tuple[int, Phrase]] = {}
    for row, (text, modifier, direction) in enumerate(
        zip(index["phrase"].astype(str), index["modifier"].astype(str), index["direction"].astype(str))
    ):
        label = (modifier, direction)
        seen = first.setdefault(text, (row, label))
        if seen[1] != label:
            raise ValueError(
                f"{source}: phrase {text!r} is labelled {seen[1]!r} in row {seen[0]} but {label!r} in row {row}"
            )
    texts = [(text, label) for text, (_, label) in first.items()]
    outside = dict.fromkeys(label for _, (_, label) in first.items() if label not in _MVV_INDEX)
    return texts + [(vocab.phrase_text(*label), label) for label in outside if vocab.phrase_text(*label) not in first]


def metric_words() -> list[str]:
    """The words the ModSim / DirSim metrics compare: "" + the 12 modifiers + the 18 direction texts."""
    return ["", *vocab.MODIFIERS, *(vocab.direction_text(d) for d in vocab.DIRECTIONS)]


# ---------------------------------------------------------------- open vocabulary
def open_vocabulary(
    texts: Sequence[str], *, encoder: "SentenceTransformer", table: PhraseTable, sigma: float
) -> list[tuple[Phrase, float]]:
    """SPEC §4: each text maps to its most similar MVV phrase when the cosine similarity exceeds ``sigma``,
    else to the empty phrase; returns ``(phrase, similarity to the best MVV phrase)`` per text."""
    sims = table.similarities(sbert.encode(encoder, list(texts)))
    best = np.argmax(sims, axis=1)
    out: list[tuple[Phrase, float]] = []
    for i, j in enumerate(best):
        s = float(sims[i, j])
        out.append((vocab.MVV_PHRASES[j] if s > sigma else ("", ""), s))
    return out

"""Phrase encodings: the binary phrase vector, the SBERT phrase table, and open-vocabulary mapping.

Where it sits: the ``embed`` stage builds a :class:`PhraseTable` once (SBERT vectors of the 235 MVV phrases and of
every free-text phrase of the data set) and writes ``data/processed/phrase_embeddings.npz``; the models read it back
with :meth:`PhraseTable.from_npz` and never load SBERT to encode training phrases again. The binary models
(``SVM_KNN``, ``DMLP_B``, ``DAE_B``) see phrases through a :class:`BinaryVector` built from the data set's words
(:meth:`BinaryVector.for_data`); the ``*_S`` models decode with :meth:`PhraseTable.nearest`; ``translate`` maps
arbitrary text with :func:`open_vocabulary`.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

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
#: ``binary.vector`` choices. ``data_words`` (default) is the authors' code as ``notebooks/results.ipynb`` ran it:
#: two slots (the modifier, the direction words joined by a space), each one-hot over the data set's sorted word list
#: (``np.unique`` of both columns, "" included), decoded by an argmax over every word of the slot. ``mvv62`` is
#: docs/method.md §4's fixed vector: two slots over "" + the 12 modifiers + the 18 directions, decoded over the words valid
#: for each slot.
BINARY_VECTORS: tuple[str, ...] = ("data_words", "mvv62")

_TEXT_DIRECTION = {vocab.direction_text(d, "space"): d for d in vocab.DIRECTIONS}


def _slot_word_label(word: str) -> str:
    """A decoded word of the ``data_words`` list back to the project's spelling ("down forward" -> "down-forward")."""
    return _TEXT_DIRECTION.get(word, word)


@dataclass(frozen=True)
class BinaryVector:
    """The binary phrase vector of the ``*_B`` models and the label codes of ``SVM_KNN``.

    ``words`` is the vocabulary every slot shares, in code order (a word's label code is its index); a phrase is two
    slot words, (modifier, direction). ``encode`` gives the one-hot vector (n, 2 * len(words)); a word outside the
    list (a phrase of an MVV word the data set never used, e.g. in ``translate``) leaves its slot all zero.
    """

    kind: str
    words: tuple[str, ...]

    def __post_init__(self) -> None:
        if self.kind not in BINARY_VECTORS:
            raise ValueError(f"binary.vector must be one of {', '.join(BINARY_VECTORS)}, got {self.kind!r}")
        if len(set(self.words)) != len(self.words) or "" not in self.words:
            raise ValueError(f"binary vector words must be distinct and include '' (got {len(self.words)} words)")

    @classmethod
    def for_data(cls, kind: str, phrases: Sequence[Phrase]) -> "BinaryVector":
        """The vector of ``kind`` for a data set: ``data_words`` lists the sorted distinct slot words of
        ``phrases`` (pass every trial of the data set, so a held-out word keeps its slot, as in the authors' code);
        ``mvv62`` ignores ``phrases``."""
        if kind == "mvv62":
            return cls(kind, vocab.MODIFIER_SLOT)
        if kind not in BINARY_VECTORS:
            raise ValueError(f"binary.vector must be one of {', '.join(BINARY_VECTORS)}, got {kind!r}")
        words = {""}
        for modifier, direction in phrases:
            words.update((str(modifier), vocab.direction_text(str(direction), "space")))
        return cls(kind, tuple(sorted(words)))

    @classmethod
    def from_params(cls, params: Mapping[str, Any], phrases: Sequence[Phrase]) -> "BinaryVector":
        """The vector ``params["binary"]["vector"]`` names, over the words of ``phrases`` (see :meth:`for_data`)."""
        return cls.for_data(str(params["binary"]["vector"]), phrases)

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "BinaryVector":
        return cls(str(config["kind"]), tuple(str(w) for w in config["words"]))

    @property
    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "words": list(self.words)}

    @property
    def size(self) -> int:
        """Words per slot."""
        return len(self.words)

    @property
    def dim(self) -> int:
        return 2 * self.size

    def _slot_words(self, phrase: Phrase) -> tuple[str, str]:
        modifier, direction = phrase
        if self.kind == "data_words":
            return str(modifier), vocab.direction_text(str(direction), "space")
        return str(modifier), str(direction)

    def codes(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """Label codes int64 (n, 2): each slot word's index in :attr:`words`, -1 for a word outside the list.

        ``mvv62`` checks each word against its slot and raises ``ValueError`` naming the phrase otherwise."""
        if self.kind == "mvv62":
            return np.stack(slot_targets(phrases), axis=1) if len(phrases) else np.zeros((0, 2), np.int64)
        index = {w: i for i, w in enumerate(self.words)}
        out = np.empty((len(phrases), 2), dtype=np.int64)
        for i, phrase in enumerate(phrases):
            out[i] = [index.get(w, -1) for w in self._slot_words(tuple(phrase))]
        return out

    def training_codes(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """:meth:`codes` of training phrases, which must all be in the list (``ValueError`` naming the first not)."""
        codes = self.codes(phrases)
        if (codes < 0).any():
            i = int(np.flatnonzero((codes < 0).any(axis=1))[0])
            raise ValueError(f"training phrase {i} {tuple(phrases[i])!r} has a word outside the binary vector's list")
        return codes

    def encode(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """One-hot float32 (n, :attr:`dim`)."""
        codes = self.codes(phrases)
        out = np.zeros((len(codes), 2, self.size), dtype=np.float32)
        rows, slots = np.nonzero(codes >= 0)
        out[rows, slots, codes[rows, slots]] = 1.0
        return out.reshape(len(codes), self.dim)

    def phrases_from_codes(self, codes: np.ndarray) -> list[Phrase]:
        codes = np.asarray(codes, dtype=np.int64)
        if self.kind == "mvv62":
            return [(vocab.MODIFIER_SLOT[m], vocab.DIRECTION_SLOT[d]) for m, d in codes]
        return [(_slot_word_label(self.words[m]), _slot_word_label(self.words[d])) for m, d in codes]

    def decode(self, scores: np.ndarray) -> list[Phrase]:
        """Phrases from (n, :attr:`dim`) scores: the argmax of each slot (``data_words``: over every word of the
        list, as the authors' code, so a slot may in principle decode a word of the other kind; ``mvv62``: over the
        words valid for the slot)."""
        scores = np.asarray(scores)
        if scores.ndim != 2 or scores.shape[1] != self.dim:
            raise ValueError(f"binary phrase scores must have shape (n, {self.dim}), got {scores.shape}")
        if self.kind == "mvv62":
            return binary_decode(scores)
        codes = np.argmax(scores.reshape(len(scores), 2, self.size), axis=2)
        return self.phrases_from_codes(codes)


def slot_targets(phrases: Sequence[Phrase]) -> tuple[np.ndarray, np.ndarray]:
    """Class indices within each 31-word ``mvv62`` slot (int64, shape (n,)).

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
    """``mvv62`` one-hot vectors, float32 (n, 62): slot 1 = modifier (or null), slot 2 = direction (or null)."""
    mods, dirs = slot_targets(phrases)
    out = np.zeros((len(phrases), BINARY_DIM), dtype=np.float32)
    rows = np.arange(len(phrases))
    out[rows, mods] = 1.0
    out[rows, SLOT + dirs] = 1.0
    return out


def binary_decode(scores: np.ndarray) -> list[Phrase]:
    """``mvv62`` phrases from (n, 62) scores: argmax of each slot over its valid words."""
    scores = np.asarray(scores)
    if scores.ndim != 2 or scores.shape[1] != BINARY_DIM:
        raise ValueError(f"binary phrase scores must have shape (n, {BINARY_DIM}), got {scores.shape}")
    mod_idx = VALID_MODIFIER_IDX[np.argmax(scores[:, VALID_MODIFIER_IDX], axis=1)]
    dir_idx = VALID_DIRECTION_IDX[np.argmax(scores[:, SLOT + VALID_DIRECTION_IDX], axis=1)]
    return [(vocab.MODIFIER_SLOT[m], vocab.DIRECTION_SLOT[d]) for m, d in zip(mod_idx, dir_idx)]


# ---------------------------------------------------------------- SBERT phrase table
def table_rows(row_of: Mapping[str, int], keys: Sequence[str], *, missing: Callable[[int, str], str]) -> np.ndarray:
    """int64 rows of ``keys`` in a lookup table; the first key it lacks is a ``KeyError`` saying ``missing(i, key)``."""
    rows = np.empty(len(keys), dtype=np.int64)
    for i, key in enumerate(keys):
        j = row_of.get(key)
        if j is None:
            raise KeyError(missing(i, key))
        rows[i] = j
    return rows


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
        join: str = vocab.DEFAULT_JOIN,
    ) -> None:
        phrases = [(str(m), str(d)) for m, d in phrases]
        vectors = np.asarray(vectors, dtype=np.float32)
        texts = [vocab.phrase_text(*p, join) for p in phrases] if texts is None else [str(t) for t in texts]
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
        vocab.direction_text("", join)  # rejects an unknown join with a clear error
        self._join = join
        self._text_row = {t: i for i, t in enumerate(texts)}
        self._is_mvv = np.array(
            [p in _MVV_INDEX and t == vocab.phrase_text(*p, join) for p, t in zip(phrases, texts)], dtype=bool
        )
        mvv_rows = {phrases[i]: i for i in np.flatnonzero(self._is_mvv)}
        missing = [p for p in vocab.MVV_PHRASES if p not in mvv_rows]
        if missing:
            raise ValueError(
                f"phrase table lacks {len(missing)} of the 235 MVV phrases (rendered with vocab.phrase_text, join {join!r}), "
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
    def join(self) -> str:
        """How the table's texts join compound directions (``embed.direction_join``)."""
        return self._join

    def text(self, phrase: Phrase) -> str:
        """The table's rendering of a phrase label."""
        return vocab.phrase_text(*phrase, self._join)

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
        rows = table_rows(self._text_row, texts, missing=lambda i, text: (
            f"text {i} {text!r} is not in the phrase table (model {self._model!r}); "
            "rerun the embed stage on a data set that contains it"))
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
            "direction_join": np.array(self._join),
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
                # tables written before the join was a param rendered "down and forward"
                join=str(arrays["direction_join"]) if "direction_join" in arrays else "and",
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
        join: str = vocab.DEFAULT_JOIN,
    ) -> "PhraseTable":
        """Encode the 235 MVV phrases, then every extra text not already among them, in one pass.

        ``extra_texts`` holds ``(text, (modifier, direction))`` pairs (free-text phrases with their labels) or
        bare texts (labelled ``("", "")``). ``model`` is recorded (default: the encoder's own name).
        """
        texts = [vocab.phrase_text(*p, join) for p in vocab.MVV_PHRASES]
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
        return cls(phrases=phrases, vectors=vectors, model=name, texts=texts, join=join)


def dataset_texts(
    index: pd.DataFrame, *, source: str = "index", join: str = vocab.DEFAULT_JOIN
) -> list[tuple[str, Phrase]]:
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
    rendered = [(vocab.phrase_text(*label, join), label) for label in outside]
    return texts + [(text, label) for text, label in rendered if text not in first]


def metric_words(join: str = vocab.DEFAULT_JOIN) -> list[str]:
    """The words the ModSim / DirSim metrics compare: "" + the 12 modifiers + the 18 direction texts."""
    return ["", *vocab.MODIFIERS, *(vocab.direction_text(d, join) for d in vocab.DIRECTIONS)]


# ---------------------------------------------------------------- open vocabulary
def open_vocabulary(
    texts: Sequence[str], *, encoder: "SentenceTransformer", table: PhraseTable, sigma: float
) -> list[tuple[Phrase, float]]:
    """docs/method.md §4: each text maps to its most similar MVV phrase when the cosine similarity exceeds ``sigma``,
    else to the empty phrase; returns ``(phrase, similarity to the best MVV phrase)`` per text."""
    sims = table.similarities(sbert.encode(encoder, list(texts)))
    best = np.argmax(sims, axis=1)
    out: list[tuple[Phrase, float]] = []
    for i, j in enumerate(best):
        s = float(sims[i, j])
        out.append((vocab.MVV_PHRASES[j] if s > sigma else ("", ""), s))
    return out

"""How a neural model sees phrases: its input vectors, its training targets, the phrase error, and decoding.

Where it sits: ``dmlp.py`` and ``dae.py`` call :func:`phrase_codec` on the model's phrase vectors (the ``binary``
models' :class:`~forcelang.phrases.BinaryVector`, the ``sbert`` models' :class:`~forcelang.phrases.PhraseTable`)
and never branch on the encoding themselves.

- binary: one-hot inputs; outputs are per-slot logits scored by softmax cross-entropy, scaled as ``ce_scale``
  says: ``vector_mean`` (the authors' code: ``-mean(Y log(softmax + 1e-9))`` over all ``n x 2W`` entries, i.e. the
  two slots' cross-entropies summed and divided by the vector length) or ``slot_sum`` (the two slots'
  cross-entropies summed, each a mean over the n trials); decoded by the argmax of each slot.
- sbert: the table's vectors of the phrases' renderings, scored by MSE, decoded to the nearest MVV phrase.

``split_errors`` is ``error`` for S splits at once (the batched trainer, ``batched.py``): outputs and targets padded
to (S, R, ...), ``rows`` a ``batched.Rows`` (``rows.sum`` sums each split's own rows, ``rows.n`` their counts); it
returns (S,), split s's ``error`` of its own rows.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from forcelang import vocab
from forcelang.phrases import BinaryVector, PhraseTable
from forcelang.vocab import Phrase

CE_SCALES = ("vector_mean", "slot_sum")


class BinaryCodec:
    def __init__(self, vector: BinaryVector, ce_scale: str) -> None:
        if ce_scale not in CE_SCALES:
            raise ValueError(f"ce_scale must be one of {', '.join(CE_SCALES)}, got {ce_scale!r}")
        self.vector, self.ce_scale, self.dim = vector, ce_scale, vector.dim

    def encode(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        """float32 (n, 2W) one-hot inputs."""
        return torch.from_numpy(self.vector.encode(phrases))

    def targets(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        """int64 (n, 2): each slot's word index (training phrases must all be in the word list)."""
        return torch.from_numpy(self.vector.training_codes(phrases))

    def error(self, logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        n = logits.shape[0]
        if self.ce_scale == "slot_sum":
            # (n, 2W) -> (2n, W): both slots in one call; the mean over 2n rows times 2 is the sum of the slot means.
            return 2.0 * F.cross_entropy(logits.reshape(2 * n, -1), targets.reshape(2 * n))
        probs = F.softmax(logits.reshape(n, 2, self.vector.size), dim=-1)
        picked = probs.gather(2, targets.reshape(n, 2, 1))  # the only non-zero entries of the one-hot Y
        return -torch.log(picked + 1e-9).sum() / (n * self.dim)

    def split_errors(self, logits: torch.Tensor, targets: torch.Tensor, rows) -> torch.Tensor:
        """:meth:`error` per split: ``logits`` (S, R, 2W), ``targets`` int64 (S, R, 2) -> (S,)."""
        s, r = logits.shape[:2]
        if self.ce_scale == "slot_sum":
            ce = F.cross_entropy(logits.reshape(s * r * 2, -1), targets.reshape(-1), reduction="none")
            return 2.0 * rows.sum(ce.reshape(s, r, 2)) / (2.0 * rows.n)
        probs = F.softmax(logits.reshape(s, r, 2, self.vector.size), dim=-1)
        picked = probs.gather(3, targets.reshape(s, r, 2, 1))
        return -rows.sum(torch.log(picked + 1e-9)) / (rows.n * self.dim)

    def decode(self, output: np.ndarray) -> list[Phrase]:
        return self.vector.decode(output)


class SbertCodec:
    """A phrase outside the MVV (e.g. a modifier with no direction) uses its rendering's row when the table holds
    one (the free-text phrases of the data set)."""

    def __init__(self, table: PhraseTable) -> None:
        self.table, self.dim = table, table.dim

    def encode(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        """float32 (n, D) SBERT vectors."""
        phrases = [tuple(p) for p in phrases]
        mvv = set(vocab.MVV_PHRASES)
        inside = [i for i, p in enumerate(phrases) if p in mvv]
        outside = [i for i, p in enumerate(phrases) if p not in mvv]
        out = np.empty((len(phrases), self.dim), dtype=np.float32)
        if inside:
            out[inside] = self.table.vectors_for([phrases[i] for i in inside])
        if outside:
            out[outside] = self.table.vectors_for_texts([self.table.text(phrases[i]) for i in outside])
        return torch.from_numpy(out)

    def targets(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        return self.encode(phrases)

    def error(self, output: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return F.mse_loss(output, targets)

    def split_errors(self, output: torch.Tensor, targets: torch.Tensor, rows) -> torch.Tensor:
        """:meth:`error` per split: ``output``, ``targets`` (S, R, D) -> (S,)."""
        return rows.sum((output - targets).square()) / (rows.n * self.dim)

    def decode(self, output: np.ndarray) -> list[Phrase]:
        return self.table.nearest(output)


def phrase_codec(vectors: BinaryVector | PhraseTable, ce_scale: str | None) -> BinaryCodec | SbertCodec:
    """The codec of a model's phrase vectors; ``ce_scale`` is required by (and only by) the binary encoding."""
    if isinstance(vectors, BinaryVector):
        if ce_scale is None:
            raise ValueError("a binary model needs ce_scale (vector_mean or slot_sum) in its params section")
        return BinaryCodec(vectors, ce_scale)
    return SbertCodec(vectors)

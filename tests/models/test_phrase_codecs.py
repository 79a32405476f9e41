"""The phrase codecs of the neural models: each phrase error against values computed by hand, encoding, decoding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forcelang import vocab
from forcelang.models.phrase_codecs import BinaryCodec, SbertCodec, phrase_codec
from forcelang.phrases import SLOT, BinaryVector, PhraseTable

MVV62 = BinaryVector.for_data("mvv62", [])


def t(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a), dtype=torch.float64)


def ce(row: np.ndarray, k: int) -> float:
    return float(np.log(np.exp(row).sum()) - row[k])


LOGITS = np.zeros((2, 2 * SLOT))
LOGITS[0, 3] = 2.0            # modifier slot, class 3 (the target) is favoured
LOGITS[0, SLOT + 0] = 1.0     # direction slot, class 0 favoured but the target is 5
LOGITS[1, SLOT + 7] = -1.0    # row 1: modifier slot uniform, direction target 7 disfavoured
TARGETS = np.array([[3, 5], [0, 7]])


def test_slot_sum_adds_the_two_slot_means() -> None:
    mod = (ce(LOGITS[0, :SLOT], 3) + ce(LOGITS[1, :SLOT], 0)) / 2
    dir_ = (ce(LOGITS[0, SLOT:], 5) + ce(LOGITS[1, SLOT:], 7)) / 2
    got = BinaryCodec(MVV62, "slot_sum").error(t(LOGITS), torch.tensor(TARGETS)).item()
    assert got == pytest.approx(mod + dir_)
    assert ce(np.zeros(SLOT), 0) == pytest.approx(np.log(31))  # a uniform slot scores log(31)


def test_vector_mean_is_the_authors_mean_over_every_entry() -> None:
    """-mean(Y log(softmax + 1e-9)) over the n x 62 entries of the one-hot target, by hand."""
    y = np.zeros_like(LOGITS)
    for i, (m, d) in enumerate(TARGETS):
        y[i, m], y[i, SLOT + d] = 1.0, 1.0
    probs = np.concatenate([np.exp(LOGITS[:, :SLOT]) / np.exp(LOGITS[:, :SLOT]).sum(1, keepdims=True),
                            np.exp(LOGITS[:, SLOT:]) / np.exp(LOGITS[:, SLOT:]).sum(1, keepdims=True)], axis=1)
    expected = -np.mean(y * np.log(probs + 1e-9))
    got = BinaryCodec(MVV62, "vector_mean").error(t(LOGITS), torch.tensor(TARGETS)).item()
    assert got == pytest.approx(expected)


def test_binary_codec_encodes_one_hot_and_decodes_the_argmax() -> None:
    vector = BinaryVector.for_data("data_words", [("slightly", "up"), ("greatly", "left")])
    codec = phrase_codec(vector, "vector_mean")
    x = codec.encode([("slightly", "up")]).numpy()
    assert x.shape == (1, vector.dim) and x.sum() == 2.0
    assert codec.decode(x) == [("slightly", "up")]
    assert codec.targets([("greatly", "left")]).tolist() == [[vector.words.index("greatly"), vector.words.index("left")]]
    with pytest.raises(ValueError, match="outside the binary vector"):
        codec.targets([("quickly", "up")])


def test_sbert_codec_scores_mse_and_decodes_the_nearest_mvv_phrase() -> None:
    table = PhraseTable(phrases=vocab.MVV_PHRASES, vectors=np.eye(235), model="one-hot")
    codec = phrase_codec(table, None)
    assert isinstance(codec, SbertCodec) and codec.dim == 235
    x = codec.encode([vocab.MVV_PHRASES[7]])
    assert codec.decode(x.numpy() + 0.1) == [vocab.MVV_PHRASES[7]]
    assert codec.error(t([[1.0, 2.0]]), t([[1.0, 0.0]])).item() == pytest.approx(2.0)


def test_a_binary_model_must_say_how_its_cross_entropy_is_scaled() -> None:
    with pytest.raises(ValueError, match="ce_scale"):
        phrase_codec(MVV62, None)
    with pytest.raises(ValueError, match="vector_mean or slot_sum|one of"):
        phrase_codec(MVV62, "mean")

"""Phrase encodings (docs/method.md §4): binary vector round trip, text rendering, the SBERT phrase table, open vocabulary."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from forcelang import sbert, vocab
from forcelang.phrases import (
    BINARY_DIM,
    VALID_DIRECTION_IDX,
    VALID_MODIFIER_IDX,
    PhraseTable,
    binary_decode,
    binary_encode,
    dataset_texts,
    metric_words,
    open_vocabulary,
    slot_targets,
)


@pytest.fixture(scope="module")
def encoder():
    return sbert.load_encoder(sbert.DEFAULT_MODEL)


@pytest.fixture(scope="module")
def table(encoder):
    return PhraseTable.encode(encoder, model=sbert.model_id(sbert.DEFAULT_MODEL))


# ---- binary
def test_binary_round_trip_of_every_mvv_phrase():
    codes = binary_encode(vocab.MVV_PHRASES)
    assert codes.shape == (235, BINARY_DIM) and codes.dtype == np.float32
    assert np.all(codes.sum(axis=1) == 2)
    assert binary_decode(codes) == list(vocab.MVV_PHRASES)


def test_slot_targets_index_the_31_word_slots():
    mods, dirs = slot_targets([("", ""), ("slightly", "backward"), ("immediately", "up")])
    assert mods.tolist() == [0, 1, 12] and dirs.tolist() == [0, 13, 30]
    assert mods.dtype == dirs.dtype == np.int64
    assert VALID_MODIFIER_IDX.tolist() == list(range(13))
    assert VALID_DIRECTION_IDX.tolist() == [0, *range(13, 31)]


def test_decode_ignores_words_invalid_for_their_slot():
    scores = np.zeros((1, BINARY_DIM), dtype=np.float32)
    scores[0, vocab.MODIFIER_SLOT.index("left")] = 9.0  # a direction in the modifier slot
    scores[0, vocab.MODIFIER_SLOT.index("softly")] = 1.0
    scores[0, 31 + vocab.DIRECTION_SLOT.index("quickly")] = 9.0  # a modifier in the direction slot
    scores[0, 31 + vocab.DIRECTION_SLOT.index("down-left")] = 1.0
    assert binary_decode(scores) == [("softly", "down-left")]


def test_encode_rejects_a_word_in_the_wrong_slot():
    with pytest.raises(ValueError, match=r"phrase 1 .*modifier 'left'"):
        binary_encode([("", "up"), ("left", "up")])
    with pytest.raises(ValueError, match="direction 'upward'"):
        binary_encode([("slightly", "upward")])


@pytest.mark.parametrize(
    ("phrase", "text"),
    [
        (("", "left"), "Move left."),
        (("slightly", "up"), "Move slightly up."),
        (("sharply", "down-forward"), "Move sharply down forward."),
        (("", "left-up"), "Move left up."),
        (("", ""), ""),
        (("quickly", ""), "Move quickly."),
    ],
)
def test_phrase_text_rendering(phrase, text):
    # docs/method.md §9: the authors' merge_phrase joins the direction words with a space; "and" is the variant
    assert vocab.phrase_text(*phrase) == text
    assert vocab.phrase_text(*phrase, "and") == text.replace("down forward", "down and forward").replace(
        "left up", "left and up")


def test_dataset_texts_are_distinct_in_first_seen_order_and_labels_must_agree():
    index = pd.DataFrame(
        {"phrase": ["go left", "up now", "go left"], "modifier": ["", "quickly", ""], "direction": ["left", "up", "left"]}
    )
    assert dataset_texts(index) == [("go left", ("", "left")), ("up now", ("quickly", "up"))]
    with_modifier_only = pd.concat([index, pd.DataFrame({"phrase": ["quick!"], "modifier": ["quickly"], "direction": [""]})])
    assert dataset_texts(with_modifier_only)[-2:] == [("quick!", ("quickly", "")), ("Move quickly.", ("quickly", ""))]
    index.loc[2, "direction"] = "right"
    with pytest.raises(ValueError, match=r"'go left' is labelled \('', 'left'\) in row 0 but \('', 'right'\) in row 2"):
        dataset_texts(index)


def test_metric_words():
    words = metric_words()
    assert len(words) == 31 and words[0] == "" and "left up" in words and "down forward" in words
    assert "down and forward" in metric_words("and")
    with pytest.raises(ValueError, match="direction join must be one of space, and"):
        metric_words("comma")


# ---- SBERT phrase table
def test_nearest_of_each_mvv_vector_is_that_phrase(table):
    assert table.dim == 384 and len(table.phrases) == 235
    assert table.nearest(table.vectors_for(vocab.MVV_PHRASES)) == list(vocab.MVV_PHRASES)
    sims = table.similarities(table.mvv_vectors)
    assert sims.shape == (235, 235)
    np.testing.assert_allclose(np.diag(sims), 1.0, atol=1e-6)


def test_vectors_for_an_unknown_phrase_is_a_clear_key_error(table):
    with pytest.raises(KeyError, match=r"phrase 1 \('slightly', 'sideways'\) is not an MVV phrase"):
        table.vectors_for([("", "up"), ("slightly", "sideways")])


def test_extra_texts_npz_round_trip(encoder, tmp_path):
    table = PhraseTable.encode(encoder, extra_texts=[("go left", ("", "left")), ("Move left.", ("", "left"))], model="m")
    assert len(table.phrases) == 236  # "Move left." is the MVV rendering, already there
    path = tmp_path / "phrase_embeddings.npz"
    table.save_npz(path)
    back = PhraseTable.from_npz(path)
    assert back.model == "m" and back.texts == table.texts and back.phrases == table.phrases
    assert back.is_mvv.tolist() == [True] * 235 + [False]
    np.testing.assert_array_equal(back.vectors, table.vectors)
    np.testing.assert_array_equal(back.vectors_for_texts(["go left"]), table.vectors[235:])


def test_table_needs_every_mvv_phrase():
    with pytest.raises(ValueError, match="lacks 1 of the 235 MVV phrases"):
        PhraseTable(phrases=list(vocab.MVV_PHRASES[:-1]), vectors=np.ones((234, 4)), model="m")


# ---- open vocabulary
def test_open_vocabulary_maps_commands_and_rejects_chatter(encoder, table):
    texts = ["Let's move right and up", "push it slightly left", "move quickly down and forward", "I like apples."]
    mapped = open_vocabulary(texts, encoder=encoder, table=table, sigma=0.5)
    phrases = [p for p, _ in mapped]
    assert phrases[0][1] == "right-up"
    assert phrases[1] == ("slightly", "left")
    assert phrases[2] == ("quickly", "down-forward")
    assert phrases[3] == ("", "") and mapped[3][1] < 0.5
    assert all(s > 0.5 for _, s in mapped[:3])


def test_open_vocabulary_below_sigma_is_the_empty_phrase(encoder, table):
    [(phrase, similarity)] = open_vocabulary(["push it slightly left"], encoder=encoder, table=table, sigma=0.99)
    assert phrase == ("", "") and 0.5 < similarity < 0.99

"""AXIS_X (forcelang/models/axis.py): directions built from their axes, held-out modifiers read through their
meaning, minimum-Bayes-risk decoding, exact save/load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import repo_params
from forcelang import vocab
from forcelang.models import load_model, make_model, save_model
from forcelang.models.axis import DIRECTION_WORDS, MODIFIER_WORDS, AxisTranslator, half_axes, word_similarities
from forcelang.phrases import BinaryVector, PhraseTable
from forcelang.preprocess import final_impulse

STEPS = 64
#: modifier -> (size of J(T), exponent of the ramp: how late the push comes)
MODIFIERS = {"": (1.0, 1.0), "slightly": (0.4, 1.0), "greatly": (2.5, 1.0), "sharply": (1.5, 0.3),
             "gradually": (1.0, 3.0)}


def push(modifier: str, direction: str, rng: np.random.Generator) -> np.ndarray:
    size, power = MODIFIERS[modifier]
    ramp = np.linspace(0.0, 1.0, STEPS) ** power
    final = vocab.direction_vector(direction) * size * rng.uniform(0.9, 1.1) + rng.normal(0, 0.03, 3)
    return (final[:, None] * ramp[None, :] + rng.normal(0, 0.002, (3, STEPS))).reshape(-1)


def study(directions=DIRECTION_WORDS, modifiers=tuple(MODIFIERS), repeats: int = 2, seed: int = 0):
    rng = np.random.default_rng(seed)
    phrases = [(m, d) for m in modifiers for d in directions for _ in range(repeats)]
    return np.array([push(m, d, rng) for m, d in phrases], dtype=np.float32), phrases


@pytest.fixture(scope="module")
def table() -> PhraseTable:
    """A phrase table where a phrase's vector is its modifier's plus its direction's: words alike by construction."""
    rng = np.random.default_rng(1)
    words = {w: rng.normal(size=32) for w in MODIFIER_WORDS + DIRECTION_WORDS}
    words["lightly"] = words["slightly"] + rng.normal(0, 0.1, 32)  # a near synonym
    vectors = [words[m] + words[d] for m, d in vocab.MVV_PHRASES]
    return PhraseTable(phrases=vocab.MVV_PHRASES, vectors=np.array(vectors), model="additive-32")


def axis(table: PhraseTable, **overrides) -> AxisTranslator:
    params = repo_params()
    params["AXIS_X"].update(overrides)
    params["models"]["sbert"]["AXIS_X"] = "axis"
    return make_model(params, "AXIS_X", phrase_vectors=table)


def test_the_shipped_section_builds_the_model(table: PhraseTable) -> None:
    model = axis(table)
    assert isinstance(model, AxisTranslator)
    assert model.params["direction_code"] == "both" and model.params["decode"] == "mbr"


def test_half_axes_split_the_unit_vector_by_sign() -> None:
    s = np.sqrt(0.5)
    np.testing.assert_allclose(half_axes("forward-left"), [0, s, 0, s, 0, 0])  # +x +y +z -x -y -z
    np.testing.assert_allclose(half_axes("down"), [0, 0, 0, 0, 0, 1])
    np.testing.assert_allclose(half_axes(""), np.zeros(6))


def test_translates_both_ways_in_distribution(table: PhraseTable) -> None:
    impulse, phrases = study()
    model = axis(table).fit(impulse, phrases)
    test_impulse, test_phrases = study(repeats=1, seed=5)
    assert model.force_to_phrase(test_impulse) == test_phrases
    predicted = final_impulse(model.phrase_to_force(test_phrases))
    true = final_impulse(test_impulse)
    cosine = (predicted * true).sum(1) / np.linalg.norm(predicted, axis=1) / np.linalg.norm(true, axis=1)
    assert cosine.min() > 0.98


@pytest.mark.parametrize("held_out", ["forward-left", "left", "down-right"])
def test_a_direction_no_trial_has_is_built_from_its_axes(table: PhraseTable, held_out: str) -> None:
    impulse, phrases = study(directions=[d for d in DIRECTION_WORDS if d != held_out])
    model = axis(table).fit(impulse, phrases)
    predicted = final_impulse(model.phrase_to_force([("", held_out)]))[0]
    assert predicted @ vocab.direction_vector(held_out) / np.linalg.norm(predicted) > 0.95
    test_impulse, test_phrases = study(directions=[held_out], repeats=1, seed=3)
    assert [d for _, d in model.force_to_phrase(test_impulse)] == [held_out] * len(test_phrases)


def test_with_direction_labels_a_held_out_direction_has_no_force(table: PhraseTable) -> None:
    impulse, phrases = study(directions=[d for d in DIRECTION_WORDS if d != "left"])
    model = axis(table, direction_code="labels").fit(impulse, phrases)
    assert np.abs(model.phrase_to_force([("greatly", "left")])).max() == 0.0
    assert np.abs(model.phrase_to_force([("greatly", "right")])).max() > 1.0


def test_a_held_out_modifier_reads_as_the_modifiers_it_resembles(table: PhraseTable) -> None:
    """``lightly`` is never trained; its vector is nearly ``slightly``'s, so its push is nearest slightly's
    (``similar``); with ``none`` it has no modifier part: the direction's push alone."""
    impulse, phrases = study()
    similar = axis(table, unseen_modifier="similar").fit(impulse, phrases)
    lightly = similar.phrase_to_force([("lightly", "up")])[0]
    trained = {m: similar.phrase_to_force([(m, "up")])[0] for m in MODIFIERS}
    distance = {m: np.linalg.norm(lightly - push) for m, push in trained.items()}
    assert min(distance, key=distance.get) == "slightly"
    assert distance["slightly"] < 0.5 * min(d for m, d in distance.items() if m != "slightly")
    none = axis(table, unseen_modifier="none").fit(impulse, phrases)
    bare = none.phrase_to_force([("lightly", "up")])
    np.testing.assert_allclose(bare, none.phrase_to_force([("softly", "up")]))  # another unseen word: the same
    assert not np.allclose(bare, none.phrase_to_force([("slightly", "up")]), atol=1e-3)


def test_mbr_decoding_picks_the_word_closest_on_average(table: PhraseTable) -> None:
    """Posterior 0.4 / 0.35 / 0.25 over three words, the last two alike: argmax takes the first, MBR the likelier
    of the pair, which is nearer to the truth in expectation (0.575 against 0.4)."""
    model = axis(table)
    words = ("a", "b", "c")
    similarity = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.9], [0.0, 0.9, 1.0]])
    posterior = np.array([[0.4, 0.35, 0.25]])
    classes = np.arange(3)
    assert model._decode(posterior, classes, similarity, words) == ["b"]
    model.params["decode"] = "argmax"
    assert model._decode(posterior, classes, similarity, words) == ["a"]


def test_mbr_can_name_a_word_no_training_trial_has(table: PhraseTable) -> None:
    """Trained on ``slightly`` pushes only (and ``greatly``), a ``slightly``-sized push decodes to the word with the
    highest expected similarity over the vocabulary: with MBR that may be any modifier, with argmax a trained one."""
    impulse, phrases = study(modifiers=("slightly", "greatly"))
    argmax = axis(table, decode="argmax").fit(impulse, phrases)
    assert {m for m, _ in argmax.force_to_phrase(impulse)} <= {"slightly", "greatly"}
    mbr = axis(table).fit(impulse, phrases)
    expected = mbr.modifier_similarity_[[MODIFIER_WORDS.index("slightly")]]
    assert MODIFIER_WORDS[int(expected.argmax())] == "slightly"  # the word itself beats its synonym


def test_a_still_recording_is_the_empty_phrase(table: PhraseTable) -> None:
    impulse, phrases = study()
    model = axis(table).fit(impulse, phrases)
    assert model.force_to_phrase(np.zeros((2, 3 * STEPS), dtype=np.float32)) == [("", ""), ("", "")]


@pytest.mark.parametrize("overrides", [{}, {"direction_code": "labels", "decode": "argmax"}])
def test_save_and_load_predict_exactly_alike(table: PhraseTable, tmp_path, overrides: dict) -> None:
    impulse, phrases = study()
    model = axis(table, **overrides).fit(impulse, phrases)
    loaded = load_model(save_model(model, tmp_path / "AXIS_X"))
    held = study(repeats=1, seed=9)[0]
    queries = [("lightly", "forward-left"), ("", "up"), ("greatly", "down-right")]
    np.testing.assert_array_equal(loaded.phrase_to_force(queries), model.phrase_to_force(queries))
    assert loaded.force_to_phrase(held) == model.force_to_phrase(held)
    config = json.loads((tmp_path / "AXIS_X" / "config.json").read_text())
    assert config["architecture"] == "axis" and config["params"] == model.params


def test_the_same_fit_writes_the_same_bytes(table: PhraseTable, tmp_path) -> None:
    impulse, phrases = study()
    for name in ("a", "b"):
        save_model(axis(table).fit(impulse, phrases), tmp_path / name)
    for file in ("state.npz", "phrase_table.npz"):
        assert (tmp_path / "a" / file).read_bytes() == (tmp_path / "b" / file).read_bytes()


@pytest.mark.parametrize("key, value", [("direction_code", "words"), ("decode", "beam"), ("alpha", 0),
                                        ("C", "abc"), ("modifier_temperature", -1.0)])
def test_a_bad_param_is_named_at_fit(table: PhraseTable, key: str, value) -> None:
    impulse, phrases = study()
    with pytest.raises(ValueError, match=f"AXIS_X.{key}"):
        axis(table, **{key: value}).fit(impulse, phrases)


def test_the_binary_vector_is_refused(table: PhraseTable) -> None:
    impulse, phrases = study()
    model = AxisTranslator(name="AXIS_X", phrase_vectors=BinaryVector.for_data("data_words", phrases),
                           **repo_params()["AXIS_X"])
    with pytest.raises(ValueError, match="models.sbert"):
        model.fit(impulse, phrases)


def test_word_similarities_read_the_phrase_table(table: PhraseTable) -> None:
    modifiers, directions = word_similarities(table)
    assert modifiers.shape == (13, 13) and directions.shape == (18, 18)
    np.testing.assert_allclose(np.diag(modifiers), 1.0)
    slightly = MODIFIER_WORDS.index("slightly")
    assert MODIFIER_WORDS[int(np.argsort(modifiers[slightly])[-2])] == "lightly"

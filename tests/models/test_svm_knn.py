"""SVM_KNN (docs/method.md §5): SVC per slot on J(T), k-NN phrase -> ramp, exact save/load through skops."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest
import skops.io

from conftest import repo_params
from forcelang import vocab
from forcelang.models import load_model, make_model
from forcelang.models.svm_knn import SVMKNN
from forcelang.phrases import BinaryVector, PhraseTable
from forcelang.preprocess import final_impulse

STEPS = 256
DIRECTIONS = ["left", "right", "up", "down", "forward", "backward"]
MODIFIERS = {"slightly": 0.5, "greatly": 2.0}


def synthetic(n: int, seed: int) -> tuple[np.ndarray, list[tuple[str, str]]]:
    """Noisy ramps toward 6 directions with two magnitudes: profiles (n, 768) and their phrases."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0.0, 1.0, STEPS) ** 1.5
    impulse, phrases = [], []
    for i in range(n):
        direction, modifier = DIRECTIONS[i % 6], list(MODIFIERS)[(i // 6) % 2]
        final = vocab.direction_vector(direction) * MODIFIERS[modifier] * rng.uniform(0.8, 1.2) + rng.normal(0, 0.1, 3)
        impulse.append((final[:, None] * ramp[None, :] + rng.normal(0, 0.01, (3, STEPS))).reshape(-1))
        phrases.append((modifier, direction))
    return np.asarray(impulse, dtype=np.float32), phrases


def svm(phrases, **overrides) -> SVMKNN:
    """An unfitted SVM_KNN from the shipped params (``overrides`` on its section), over the words of ``phrases``."""
    params = repo_params()
    params["SVM_KNN"].update(overrides)
    return make_model(params, "SVM_KNN", phrase_vectors=BinaryVector.for_data("data_words", phrases))


def fit_svm(impulse, phrases, **overrides) -> SVMKNN:
    return svm(phrases, **overrides).fit(impulse, phrases)


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


@pytest.fixture(scope="module")
def fitted() -> SVMKNN:
    return fit_svm(*synthetic(72, seed=0))


@pytest.fixture(scope="module")
def phrase_mean() -> SVMKNN:
    """The project's variant: k-NN over distinct phrases, the rectangle-rule ramp."""
    return fit_svm(*synthetic(72, seed=0), knn="phrase_mean", ramp="cumulative")


# ---- the authors' SVMKNNModel (docs/method.md §9), by hand
THREE = [(("slightly", "up"), (0.0, 0.0, 1.0)), (("greatly", "up"), (0.0, 0.0, 3.0)), (("greatly", "left"), (-2.0, 0.0, 0.0))]


def three_trials() -> tuple[np.ndarray, list[tuple[str, str]]]:
    ramp = np.linspace(0.0, 1.0, STEPS)
    impulse = np.stack([(np.array(final)[:, None] * ramp).reshape(-1) for _, final in THREE]).astype(np.float32)
    return impulse, [phrase for phrase, _ in THREE]


def test_nearest_trial_over_label_codes_differs_from_the_phrase_mean():
    # data_words: "" greatly left slightly up -> codes 0..4. ("", "up") = (0, 4) is at distance 3 from
    # (slightly, up) = (3, 4), 1 from (greatly, up) = (1, 4), sqrt(5) from (greatly, left) = (1, 2): the nearest trial
    # is (greatly, up), J = (0, 0, 3). In one-hot phrase space both "up" phrases are one word away: their mean, 2.
    impulse, phrases = three_trials()
    code = fit_svm(impulse, phrases)
    assert code.phrase_vectors.words == ("", "greatly", "left", "slightly", "up")
    np.testing.assert_allclose(code.predict_final([("", "up")]), [[0.0, 0.0, 3.0]])
    mean = fit_svm(impulse, phrases, knn="phrase_mean")
    np.testing.assert_allclose(mean.predict_final([("", "up")]), [[0.0, 0.0, 2.0]])


def test_default_ramp_is_the_authors_linspace():
    impulse, phrases = three_trials()
    profile = fit_svm(impulse, phrases).phrase_to_force([("greatly", "left")]).reshape(3, STEPS)
    np.testing.assert_allclose(profile[0], -2.0 * np.arange(STEPS) / (STEPS - 1), rtol=1e-6)  # i / 255
    np.testing.assert_array_equal(profile[1:], 0.0)


def test_translates_both_ways_on_held_out_trials(fitted):
    impulse, phrases = synthetic(60, seed=1)
    predicted = fitted.force_to_phrase(impulse)
    direction_acc = np.mean([p[1] == t[1] for p, t in zip(predicted, phrases)])
    modifier_acc = np.mean([p[0] == t[0] for p, t in zip(predicted, phrases)])
    assert direction_acc > 0.9 and modifier_acc > 0.8  # chance: 1/6 and 1/2
    forces = fitted.phrase_to_force(phrases)
    assert forces.shape == (60, 768) and forces.dtype == np.float32
    assert cosine(final_impulse(forces), final_impulse(impulse)).mean() > 0.9


def test_profile_is_the_straight_line_ending_at_the_training_mean(phrase_mean):
    impulse, phrases = synthetic(72, seed=0)
    profile = phrase_mean.phrase_to_force([("greatly", "up")]).reshape(3, STEPS)
    mine = np.array([p == ("greatly", "up") for p in phrases])
    np.testing.assert_allclose(profile[:, -1], final_impulse(impulse[mine]).mean(0), rtol=1e-6)
    np.testing.assert_allclose(profile[:, 0], profile[:, -1] / STEPS, rtol=1e-6)
    np.testing.assert_allclose(np.diff(profile, axis=1), profile[:, -1:] / STEPS * np.ones((1, STEPS - 1)), atol=1e-6)


def test_unseen_combination_uses_the_phrases_sharing_a_word(phrase_mean):
    # ("lightly", "up") is unseen; nearest distinct training phrases are ("slightly"|"greatly", "up").
    profile = phrase_mean.phrase_to_force([("lightly", "up")]).reshape(3, STEPS)
    expected = (phrase_mean.predict_final([("slightly", "up")]) + phrase_mean.predict_final([("greatly", "up")])) / 2
    np.testing.assert_allclose(profile[:, -1], expected[0], rtol=1e-6)


def test_single_class_slot_is_a_constant():
    impulse, phrases = synthetic(12, seed=2)
    model = fit_svm(impulse, [("", d) for _, d in phrases])
    assert model.modifier_ == model.phrase_vectors.words.index("")
    assert {m for m, _ in model.force_to_phrase(impulse)} == {""}


def test_save_load_round_trips_predictions_exactly(fitted, tmp_path):
    fitted.save(tmp_path / "SVM_KNN")
    config = json.loads((tmp_path / "SVM_KNN" / "config.json").read_text())
    assert config["name"] == "SVM_KNN" and config["architecture"] == "svm_knn" and config["params"]["C"] == 32.0
    assert "scikit-learn" in config["versions"] and config["force_dim"] == 3 * STEPS
    back = load_model(tmp_path / "SVM_KNN")
    assert isinstance(back, SVMKNN)
    impulse, phrases = synthetic(30, seed=3)
    assert back.force_to_phrase(impulse) == fitted.force_to_phrase(impulse)
    np.testing.assert_array_equal(back.phrase_to_force(phrases), fitted.phrase_to_force(phrases))


def test_fit_is_deterministic_and_built_from_params():
    impulse, phrases = synthetic(36, seed=4)
    a, b = fit_svm(impulse, phrases), fit_svm(impulse, phrases)
    assert a.params == {k: v for k, v in repo_params()["SVM_KNN"].items()}
    assert a.force_to_phrase(impulse) == b.force_to_phrase(impulse)
    np.testing.assert_array_equal(a.phrase_to_force(phrases), b.phrase_to_force(phrases))


def test_profile_length_follows_the_data_steps():
    impulse, phrases = synthetic(36, seed=4)
    short = impulse.reshape(36, 3, STEPS)[:, :, 1::2].reshape(36, -1)  # 128 steps
    model = fit_svm(short, phrases)
    assert model.phrase_to_force(phrases[:2]).shape == (2, 3 * 128)
    with pytest.raises(ValueError, match=r"shape \(n, 384\)"):
        model.force_to_phrase(impulse)


def test_bad_input_is_a_clear_error():
    impulse, phrases = synthetic(6, seed=5)
    with pytest.raises(ValueError, match=r"shape \(n, 3 \* steps\)"):
        fit_svm(impulse[:, :100], phrases)
    with pytest.raises(ValueError, match="6 impulse rows but 5 phrases"):
        svm(phrases).fit(impulse, phrases[:5])
    impulse[2, 7] = np.nan
    with pytest.raises(ValueError, match="row 2"):
        fit_svm(impulse, phrases)
    with pytest.raises(ValueError, match="models.binary"):
        table = PhraseTable(phrases=vocab.MVV_PHRASES, vectors=np.eye(235), model="one-hot")
        make_model({**repo_params(), "models": {"sbert": {"SVM_KNN": "svm_knn"}}}, "SVM_KNN", phrase_vectors=table)


def test_load_refuses_types_outside_the_allow_list(fitted, tmp_path):
    folder = tmp_path / "SVM_KNN"
    fitted.save(folder)
    skops.io.dump({"modifier": collections.Counter(a=1)}, folder / "model.skops")
    with pytest.raises(ValueError, match=r"model\.skops: refusing to load types .*collections\.Counter"):
        SVMKNN.load(folder)

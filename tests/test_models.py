"""The four neural translators: layer sizes, translation on a clean synthetic study, save/load, determinism.

The synthetic study: 6 basic directions x 3 modifiers, each trial an impulse ramp from 0 to ``A`` along the
direction over ``d`` seconds (``A``, ``d`` set by the modifier) with a little noise, 6 trials per phrase (108).
"""

from __future__ import annotations

import numpy as np
import pytest

from forcelang import vocab
from forcelang.models import MODELS, load_model, make_model
from forcelang.models.nets import parameter_count
from forcelang.models.training import set_threads
from forcelang.phrases import BINARY_DIM, PhraseTable

STEPS, T = 256, 4.0
DIRECTIONS = ("left", "right", "forward", "backward", "up", "down")
MODIFIERS = {"slightly": (0.4, 1.0), "greatly": (1.6, 2.0), "quickly": (1.0, 0.5)}  # word: (A, d)
NEURAL = ("DMLP_B", "DMLP_S", "DAE_B", "DAE_S")
SBERT_DIM = 384


def synthetic_study(repeats: int = 6, seed: int = 0) -> tuple[np.ndarray, list[vocab.Phrase]]:
    rng = np.random.default_rng(seed)
    t = np.linspace(T / STEPS, T, STEPS)
    impulse, phrases = [], []
    for modifier, (amp, dur) in MODIFIERS.items():
        for direction in DIRECTIONS:
            for _ in range(repeats):
                a = amp * rng.uniform(0.9, 1.1)
                ramp = a * np.clip(t / (dur * rng.uniform(0.9, 1.1)), 0.0, 1.0)
                profile = vocab.direction_vector(direction)[:, None] * ramp[None, :]
                impulse.append((profile + rng.normal(0.0, 0.01, profile.shape)).ravel())
                phrases.append((modifier, direction))
    return np.asarray(impulse, dtype=np.float32), phrases


def cosine_final(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    p, q = pred.reshape(-1, 3, STEPS)[:, :, -1], true.reshape(-1, 3, STEPS)[:, :, -1]
    return (p * q).sum(1) / (np.linalg.norm(p, axis=1) * np.linalg.norm(q, axis=1))


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> None:
    """One torch thread: the cores are shared, and two spinning threads on a busy machine crawl."""
    set_threads(1)


@pytest.fixture(scope="module")
def table() -> PhraseTable:
    """Random 384-d phrase vectors stand in for SBERT: decoding only needs distinct directions in space."""
    rng = np.random.default_rng(1)
    return PhraseTable(phrases=vocab.MVV_PHRASES, vectors=rng.normal(size=(235, SBERT_DIM)), model="random-384")


@pytest.fixture(scope="module")
def study() -> tuple[np.ndarray, list[vocab.Phrase]]:
    return synthetic_study()


def build(name: str, table: PhraseTable, **params):
    return make_model(name, params, phrase_table=table)


def test_registry_names_the_five_models() -> None:
    assert list(MODELS) == ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_S"]
    assert all(cls.name == name for name, cls in MODELS.items())


@pytest.mark.parametrize("name", NEURAL)
def test_parameter_count_matches_the_layer_sizes(name: str, table: PhraseTable, study) -> None:
    model = build(name, table, epochs=1).fit(*study)
    # *_B: two slots over the study's sorted word list ("" + its modifiers + its direction texts)
    words = {"", *(m for m, _ in study[1]), *(vocab.direction_text(d) for _, d in study[1])}
    p = 2 * len(words) if name.endswith("_B") else SBERT_DIM

    def dense(sizes: list[int]) -> int:  # weights + biases, by hand
        return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))

    if name.startswith("DMLP"):
        expected = dense([768, 512, 128, p]) + dense([p, 512, 128, 768])
    else:
        expected = (
            dense([768, 512, 128, 16]) + dense([16, 128, 512, 768])
            + dense([p, 512, 128, 16]) + dense([16, 128, 512, p])
        )
    assert sum(w.numel() for w in model.nets_.parameters()) == expected
    assert parameter_count([768, 512, 128, 16]) == 768 * 512 + 512 + 512 * 128 + 128 + 128 * 16 + 16


@pytest.mark.parametrize("name", ["DAE_B", "DAE_S"])
def test_dae_translates_both_ways_better_than_chance(name: str, table: PhraseTable, study) -> None:
    impulse, phrases = study
    test_impulse, test_phrases = synthetic_study(repeats=2, seed=7)  # fresh noise, same phrases
    model = build(name, table, epochs=150).fit(impulse, phrases)

    predicted = model.force_to_phrase(test_impulse)
    direction_acc = np.mean([p[1] == q[1] for p, q in zip(predicted, test_phrases)])
    modifier_acc = np.mean([p[0] == q[0] for p, q in zip(predicted, test_phrases)])
    cosine = cosine_final(model.phrase_to_force(test_phrases), test_impulse)
    # observed after 100-200 epochs: 1.0, 1.0 and > 0.99 for both models
    assert direction_acc > 0.9, direction_acc     # chance 1/6
    assert modifier_acc > 0.8, modifier_acc       # chance 1/3
    assert np.mean(cosine) > 0.95, np.mean(cosine)


@pytest.mark.parametrize("name", NEURAL)
def test_save_load_round_trips_predictions_exactly(name: str, table: PhraseTable, study, tmp_path) -> None:
    impulse, phrases = study
    model = build(name, table, epochs=5).fit(impulse, phrases)
    model.save(tmp_path / name)
    loaded = load_model(tmp_path / name)
    assert type(loaded) is type(model)
    assert loaded.config["params"] == model.config["params"]
    assert np.array_equal(loaded.phrase_to_force(phrases), model.phrase_to_force(phrases))
    assert loaded.force_to_phrase(impulse) == model.force_to_phrase(impulse)


@pytest.mark.parametrize("name", ["DMLP_S", "DAE_B"])
def test_same_seed_same_predictions_other_seed_differs(name: str, table: PhraseTable, study) -> None:
    impulse, phrases = study
    a = build(name, table, epochs=5, seed=3).fit(impulse, phrases).phrase_to_force(phrases)
    b = build(name, table, epochs=5, seed=3).fit(impulse, phrases).phrase_to_force(phrases)
    c = make_model(name, {"epochs": 5, "seed": 3}, phrase_table=table, seed=4).fit(impulse, phrases)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c.phrase_to_force(phrases))


def test_sbert_models_need_a_phrase_table() -> None:
    with pytest.raises(ValueError, match="PhraseTable"):
        make_model("DAE_S", {})


def test_unknown_params_and_bad_inputs_are_named(table: PhraseTable, study) -> None:
    with pytest.raises(TypeError, match="widht"):
        make_model("DAE_B", {"widht": 3})
    with pytest.raises(ValueError, match="768"):
        make_model("DMLP_B", {"epochs": 1}).fit(np.zeros((3, 10), np.float32), [("", "up")] * 3)
    with pytest.raises(ValueError, match="one phrase per row"):
        make_model("DMLP_B", {"epochs": 1}).fit(study[0], study[1][:-1])


@pytest.mark.parametrize(
    "params",
    [
        {"contrastive": "margin", "margin_sign": -1.0},
        {"contrastive": "margin", "margin_sign": 1.0, "k_t": 0.5},  # k_r != k_t: halves scored apart
        {"precision": "bf16"},
    ],
)
def test_dae_variants_train(params: dict, table: PhraseTable, study) -> None:
    model = build("DAE_B", table, epochs=3, **params).fit(*study, progress=True)
    assert np.isfinite(model.loss_)
    assert np.all(np.isfinite(model.phrase_to_force(study[1][:4])))
    assert model.config["params"] | params == model.config["params"]


def test_noise_and_dropout_draws_have_the_intended_distribution() -> None:
    import torch

    from forcelang.models.training import DropoutMasks, Noise, generator

    gen = generator(0)
    factor = Noise((400, 768), 0.05, gen)(torch.ones(400, 768))
    assert 0.95 < factor.min() and factor.max() < 1.05
    assert abs(factor.mean().item() - 1.0) < 1e-3
    # every one of the four 16-bit lanes of a 64-bit draw is uniform (the columns cycle through them)
    lane_means = factor.reshape(-1, 4).mean(0)
    assert torch.all((lane_means - 1.0).abs() < 1e-3), lane_means
    masks = DropoutMasks([(400, 512), (400, 128)], 0.1, gen).draw()
    for mask in masks:
        assert mask.unique().tolist() == [0.0, pytest.approx(1 / 0.9, rel=1e-4)]
        assert abs((mask == 0).float().mean().item() - 0.1) < 0.005
        assert abs(mask.mean().item() - 1.0) < 0.01

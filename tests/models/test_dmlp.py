"""DMLP (DMLP_B, DMLP_S): layer sizes and activations, translation, and profiles of another length than 256 steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import repo_params, synthetic_study
from forcelang import vocab
from forcelang.models import make_model
from forcelang.models.training import set_threads
from forcelang.phrases import BinaryVector, PhraseTable


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> None:
    set_threads(1)


def dmlp(name: str, phrases, *, epochs: int, **overrides):
    params = repo_params(epochs=epochs)
    params[name].update(overrides)
    if name == "DMLP_B":
        vectors = BinaryVector.for_data("data_words", phrases)
    else:
        vectors = PhraseTable(phrases=vocab.MVV_PHRASES, model="random-64",
                              vectors=np.random.default_rng(1).normal(size=(235, 64)))
    return make_model(params, name, phrase_vectors=vectors)


@pytest.mark.parametrize("name", ["DMLP_B", "DMLP_S"])
def test_nets_are_the_authors_mlps(name: str) -> None:
    study = synthetic_study(repeats=1)
    model = dmlp(name, study[1], epochs=1).fit(*study)
    f2p, p2f = model.nets_.force_to_phrase, model.nets_.phrase_to_force
    p = model.codec.dim
    assert [m.out_features for m in f2p if isinstance(m, torch.nn.Linear)] == [512, 128, p]
    assert [m.out_features for m in p2f if isinstance(m, torch.nn.Linear)] == [512, 128, 768]
    # force -> phrase: SiLU without dropout; phrase -> force: ReLU + Dropout(0.1) after both hidden layers
    assert [type(m).__name__ for m in f2p] == ["Linear", "SiLU", "Linear", "SiLU", "Linear"]
    # (an nn.Dropout: training.BernoulliDropout, which is nn.Dropout on the CPU)
    names = ["Dropout" if isinstance(m, torch.nn.Dropout) else type(m).__name__ for m in p2f]
    assert names == ["Linear", "ReLU", "Dropout", "Linear", "ReLU", "Dropout", "Linear"]


def test_translates_both_ways_better_than_chance() -> None:
    impulse, phrases = synthetic_study()
    test_impulse, test_phrases = synthetic_study(repeats=2, seed=7)
    model = dmlp("DMLP_B", phrases, epochs=150).fit(impulse, phrases)
    predicted = model.force_to_phrase(test_impulse)
    assert np.mean([p == q for p, q in zip(predicted, test_phrases)]) > 0.8  # chance 1/18
    error = np.mean((model.phrase_to_force(test_phrases) - test_impulse) ** 2)
    assert error < 0.1 * np.mean(test_impulse**2)


@pytest.mark.parametrize("name", ["DMLP_B", "DMLP_S"])
def test_profiles_of_128_steps_and_another_duration(name: str) -> None:
    impulse, phrases = synthetic_study(repeats=1, steps=128, duration=3.0)
    model = dmlp(name, phrases, epochs=2).fit(impulse, phrases)
    assert model.phrase_to_force(phrases[:3]).shape == (3, 384)
    assert sum(w.numel() for w in model.nets_.phrase_to_force.parameters()) > 0
    with pytest.raises(ValueError, match=r"shape \(n, 384\)"):
        model.force_to_phrase(np.zeros((2, 768), np.float32))

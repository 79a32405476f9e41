"""The pieces the neural architectures share: the MLP, the seeded loop, the input noise, the files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import repo_params, synthetic_study
from forcelang.models import load_model, make_model, save_model
from forcelang.models.training import (LaneDropout, fit_full_batch, mlp, multiplicative_noise, resolve_batched,
                                       resolve_device, resolve_precision, seeded, set_threads)
from forcelang.phrases import BinaryVector


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> None:
    set_threads(1)


def test_mlp_puts_activation_and_dropout_after_hidden_layers_only() -> None:
    net = mlp([8, 4, 2], activation="silu", dropout=0.25)
    assert [type(m).__name__ for m in net] == ["Linear", "SiLU", "BernoulliDropout", "Linear"]
    assert isinstance(net[2], torch.nn.Dropout)  # nn.Dropout itself on the CPU
    assert [type(m).__name__ for m in mlp([8, 4, 4, 2])] == ["Linear", "ReLU", "Linear", "ReLU", "Linear"]
    with pytest.raises(ValueError, match="activation"):
        mlp([2, 2], activation="tanh")


def test_noise_is_a_uniform_factor_around_one() -> None:
    with seeded(0):
        factor = multiplicative_noise(torch.ones(400, 768), 0.05)
    assert 0.95 <= factor.min() and factor.max() <= 1.05
    assert abs(factor.mean().item() - 1.0) < 1e-3
    assert abs(factor.std().item() - 0.05 / np.sqrt(3)) < 1e-3  # the standard deviation of U(-a, a) is a / sqrt(3)
    assert multiplicative_noise(torch.ones(2, 2), 0.0).eq(1).all()


def test_seeded_draws_repeat_and_leave_the_callers_random_state_alone() -> None:
    torch.manual_seed(123)
    expected_next = torch.rand(3)
    torch.manual_seed(123)
    with seeded(7):
        a = torch.rand(3)
    with seeded(7):
        b = torch.rand(3)
    assert torch.equal(a, b)
    assert torch.equal(torch.rand(3), expected_next)


def test_fit_full_batch_lowers_the_loss_and_rejects_bad_settings() -> None:
    with seeded(0):
        net = mlp([4, 8, 1])
        x, y = torch.randn(64, 4), torch.randn(64, 1)
        first = torch.nn.functional.mse_loss(net(x), y).item()
        last = fit_full_batch(net, lambda: torch.nn.functional.mse_loss(net(x), y), epochs=50, lr=1e-2)
    assert last < first and not net.training
    with pytest.raises(ValueError, match="precision"):
        fit_full_batch(net, lambda: net(x).sum(), epochs=1, lr=1e-3, precision="fp16")
    with pytest.raises(ValueError, match="epochs"):
        fit_full_batch(net, lambda: net(x).sum(), epochs=0, lr=1e-3)


@pytest.mark.parametrize("name", ["DMLP_B", "DAE_B"])
def test_same_seed_same_model_other_seed_differs(name: str) -> None:
    impulse, phrases = synthetic_study(repeats=2)
    params, vectors = repo_params(epochs=5), BinaryVector.for_data("data_words", phrases)
    a = make_model(params, name, phrase_vectors=vectors).fit(impulse, phrases).phrase_to_force(phrases)
    b = make_model(params, name, phrase_vectors=vectors).fit(impulse, phrases).phrase_to_force(phrases)
    c = make_model(params, name, phrase_vectors=vectors, seed=4).fit(impulse, phrases).phrase_to_force(phrases)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("name", ["DMLP_S", "DAE_S", "DMLP_B", "DAE_B"])
def test_save_load_round_trips_predictions_exactly(name: str, tmp_path) -> None:
    from forcelang import vocab
    from forcelang.phrases import PhraseTable

    impulse, phrases = synthetic_study(repeats=1)
    vectors = (BinaryVector.for_data("data_words", phrases) if name.endswith("_B") else
               PhraseTable(phrases=vocab.MVV_PHRASES, vectors=np.eye(235), model="one-hot"))
    model = make_model(repo_params(epochs=5), name, phrase_vectors=vectors).fit(impulse, phrases)
    loaded = load_model(save_model(model, tmp_path / name))
    assert type(loaded) is type(model) and loaded.name == name and loaded.params == model.params
    assert loaded.encoding == model.encoding == ("binary" if name.endswith("_B") else "sbert")
    assert np.array_equal(loaded.phrase_to_force(phrases), model.phrase_to_force(phrases))
    assert loaded.force_to_phrase(impulse) == model.force_to_phrase(impulse)
    assert (tmp_path / name / "phrase_table.npz").is_file() == name.endswith("_S")


@pytest.mark.parametrize("amx, avx512_bf16, expected", [(True, False, "bf16"), (False, True, "bf16"),
                                                         (False, False, "fp32")])
def test_auto_precision_is_bf16_only_where_the_cpu_has_native_bf16(monkeypatch, amx, avx512_bf16,
                                                                    expected) -> None:
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    assert resolve_precision("auto") == expected
    assert resolve_precision("fp32") == "fp32"
    params = repo_params(epochs=1)
    params["train"]["precision"] = "auto"
    params["train"]["device"] = "cpu"  # auto would follow a GPU where there is one
    _, phrases = synthetic_study(repeats=1)
    model = make_model(params, "DMLP_B", phrase_vectors=BinaryVector.for_data("data_words", phrases))
    assert model.params["precision"] == expected  # what the fit runs in and what config.json records


def test_bf16_without_native_support_warns_and_unknown_precisions_fail(monkeypatch) -> None:
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    with pytest.warns(RuntimeWarning, match="emulated"):
        assert resolve_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="auto, fp32, bf16"):
        resolve_precision("fp16")


def test_lane_dropout_drops_p_of_the_units_and_keeps_the_mean() -> None:
    x = torch.ones(400, 1000)
    drop = LaneDropout(0.1).train()
    with seeded(0):
        y = drop(x)
    with seeded(0):
        assert torch.equal(drop(x), y)  # drawn from torch's seeded generator
    assert abs((y == 0).float().mean().item() - 0.1) < 0.003
    assert torch.allclose(y[y != 0], torch.full_like(y[y != 0], 1 / 0.9))
    assert abs(y.mean().item() - 1.0) < 0.005
    assert torch.equal(drop.eval()(x), x)  # no dropout when predicting
    lanes = mlp([8, 16, 4], dropout=0.1, random_draws="lanes16")
    assert isinstance(lanes[2], LaneDropout)
    with pytest.raises(ValueError, match="random_draws"):
        mlp([8, 16, 4], dropout=0.1, random_draws="fast")


def test_lane_random_draws_train_the_same_method_on_other_draws() -> None:
    impulse, phrases = synthetic_study(repeats=2)
    vectors = BinaryVector.for_data("data_words", phrases)
    fits = {}
    for masks in ("torch", "lanes16"):
        params = repo_params(epochs=40)
        params["train"]["random_draws"] = masks
        model = make_model(params, "DAE_B", phrase_vectors=vectors)
        fits[masks] = model.fit(impulse, phrases)
        assert model.params["random_draws"] == masks
    a, b = (fits[m].phrase_to_force(phrases) for m in ("torch", "lanes16"))
    assert not np.array_equal(a, b)
    assert abs(fits["torch"].loss_ - fits["lanes16"].loss_) < 0.25 * fits["torch"].loss_


def test_lane_noise_is_a_uniform_factor_around_one() -> None:
    x = torch.full((300, 1000), 2.0)
    with seeded(1):
        y = multiplicative_noise(x, 0.05, "lanes16") / 2.0
    assert 0.95 <= y.min().item() < 0.9502 and 1.0498 < y.max().item() <= 1.05
    assert abs(y.mean().item() - 1.0) < 1e-3
    assert abs(y.std().item() - 0.05 / 3 ** 0.5) < 1e-3  # the standard deviation of U(0.95, 1.05)


def test_device_auto_is_the_cpu_here_and_cuda_without_a_gpu_fails_clearly(monkeypatch) -> None:
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == resolve_device("cpu") == "cpu"
    with pytest.raises(ValueError, match=r"train.device: cuda, but torch .* sees no CUDA device on this machine"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="train.device must be one of auto, cpu, cuda"):
        resolve_device("gpu")
    # a model set to cuda is built (a model fitted on a GPU loads anywhere), but it does not fit here
    params = repo_params(epochs=1)
    params["train"]["device"] = "cuda"
    impulse, phrases = synthetic_study(repeats=1)
    model = make_model(params, "DMLP_B", phrase_vectors=BinaryVector.for_data("data_words", phrases))
    with pytest.raises(ValueError, match="sees no CUDA device"):
        model.fit(impulse, phrases)
    params["train"]["device"] = "auto"
    assert make_model(params, "DMLP_B", phrase_vectors=model.phrase_vectors).fit(impulse, phrases).device_ == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda"


def test_batched_is_on_for_cuda_only_unless_set() -> None:
    assert resolve_batched("auto", "cuda") and not resolve_batched("auto", "cpu")
    assert resolve_batched(True, "cpu") and not resolve_batched(False, "cuda")
    with pytest.raises(ValueError, match="train.batched must be auto, true or false"):
        resolve_batched("yes", "cpu")


def test_auto_precision_on_cuda_follows_the_gpu(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert resolve_precision("auto", "cuda") == resolve_precision("auto", "auto") == "bf16"
    assert resolve_precision("fp32", "cuda") == "fp32"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    assert resolve_precision("auto", "cuda") == "fp32"

"""The batched trainer (``forcelang/models/batched.py``): each split's draws are its separate fit's, a batched fit of
3 splits of different sizes ends where the 3 separate fits end, and a model fitted together saves and loads as one
fitted alone. On the CPU; the device settings are in ``test_training.py``."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from conftest import repo_params, synthetic_study
from forcelang import vocab
from forcelang.models import load_model, make_model, save_model
from forcelang.models.batched import Rows, can_fit_together, fit_together
from forcelang.models.training import (BernoulliDropout, LaneDropout, draw_generator, multiplicative_noise,
                                       native_bf16, seeded, set_threads)
from forcelang.phrases import BinaryVector, PhraseTable

NEURAL = ("DMLP_B", "DMLP_S", "DAE_B", "DAE_S")
ROWS = [(0, 40), (40, 65), (50, 104)]  # three training sets of 40, 25 and 54 rows (overlapping, as splits do)
ATOL = 1e-5


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> None:
    set_threads(1)


@pytest.fixture(scope="module")
def study():
    return synthetic_study(repeats=6)  # 108 trials, 18 phrases


def vectors_for(name: str, phrases):
    if name.endswith("_B"):
        return BinaryVector.for_data("data_words", phrases)
    rng = np.random.default_rng(3)
    return PhraseTable(phrases=vocab.MVV_PHRASES, vectors=rng.normal(size=(235, 24)), model="random-24")


def small_params(random_draws: str = "torch", **overrides) -> dict:
    """Short fits of small nets, with dropout in every net that has any (DMLP's force -> phrase net too) and noise."""
    params = repo_params(epochs=12)
    params["train"]["random_draws"] = random_draws
    for name in NEURAL:
        params[name]["hidden"] = [24, 12]
    for name in ("DAE_B", "DAE_S"):
        params[name]["latent_dim"] = 6
    for name in ("DMLP_B", "DMLP_S"):
        params[name]["dropout_force_to_phrase"] = 0.2
    for key, value in overrides.items():
        model, field = key.split(".")
        params[model][field] = value
    return params


def outputs(model, impulse, phrases) -> dict[str, np.ndarray]:
    """What a fitted model computes: phrase -> force, and force -> phrase's raw outputs (logits or SBERT vectors;
    for a DAE also the force latents)."""
    nets, x = model.nets_, torch.from_numpy(impulse)
    with torch.inference_mode():
        if hasattr(nets, "force_encoder"):
            latents = nets.force_encoder(x)
            raw = {"latents": latents.numpy(), "force_to_phrase": nets.phrase_decoder(latents).numpy()}
        else:
            raw = {"force_to_phrase": nets.force_to_phrase(x).numpy()}
    return {"phrase_to_force": model.phrase_to_force(phrases), **raw}


def separate_and_together(name: str, params: dict, study, rows=ROWS) -> tuple[list, list]:
    impulse, phrases = study
    vectors = vectors_for(name, phrases)
    pairs = [(impulse[a:b], phrases[a:b]) for a, b in rows]
    seeds = [11, 12, 13]
    separate = [make_model(params, name, phrase_vectors=vectors, seed=s).fit(*pair) for s, pair in zip(seeds, pairs)]
    together = fit_together([make_model(params, name, phrase_vectors=vectors, seed=s) for s in seeds], pairs)
    return separate, together


def assert_same_fits(separate: list, together: list, study) -> None:
    impulse, phrases = study
    for alone, batched in zip(separate, together):
        want, got = outputs(alone, impulse, phrases), outputs(batched, impulse, phrases)
        for key in want:
            np.testing.assert_allclose(got[key], want[key], rtol=0, atol=ATOL, err_msg=f"{alone.name} {key}")


@pytest.mark.parametrize("random_draws", ["torch", "lanes16"])
def test_each_splits_draws_are_those_of_its_separate_fit(random_draws: str) -> None:
    """Noise and dropout of split s, drawn into its rows of a padded batch from its generator, equal the separate
    fit's (the same state of torch's seeded generator), bit for bit; padding rows are zero."""
    counts, d = [7, 3, 5], 11
    x = torch.rand(3, 7, d) + 0.5
    module = (LaneDropout if random_draws == "lanes16" else BernoulliDropout)(0.3).train()
    expected, generators = [], []
    for s, count in enumerate(counts):
        with seeded(100 + s):
            generators.append(draw_generator("cpu"))
            noisy = multiplicative_noise(x[s, :count], 0.05, random_draws)
            expected.append((noisy, module(noisy)))
    rows = Rows.of(counts, generators, device="cpu")
    noisy = rows.noise(x, 0.05, random_draws)
    dropped = rows.dropout(noisy, module)
    for s, count in enumerate(counts):
        assert torch.equal(noisy[s, :count], expected[s][0])
        assert torch.equal(dropped[s, :count], expected[s][1])
        assert not noisy[s, count:].any() and not dropped[s, count:].any()


def test_bernoulli_dropout_is_nn_dropout_on_the_cpu() -> None:
    x = torch.rand(50, 40)
    with seeded(4):
        expected = torch.nn.Dropout(0.1).train()(x)
    with seeded(4):
        assert torch.equal(BernoulliDropout(0.1).train()(x), expected)


def test_the_stacked_decoder_batch_is_each_splits_cat_of_its_rows() -> None:
    rows = Rows.of([2, 3], [torch.Generator()] * 2, device="cpu")
    first, second = torch.arange(18.0).reshape(2, 3, 3), -torch.arange(18.0).reshape(2, 3, 3)
    both = rows.stack(first, second)
    assert both.shape == (2, 6, 3)
    assert torch.equal(both[0, :4], torch.cat([first[0, :2], second[0, :2]]))
    assert torch.equal(both[1], torch.cat([first[1], second[1]]))
    a, b = rows.unstack(both)
    assert torch.equal(a[0, :2], first[0, :2]) and torch.equal(b[0, :2], second[0, :2])
    assert torch.equal(a[1], first[1]) and torch.equal(b[1], second[1])
    assert rows.doubled().counts == (4, 6) and rows.doubled().size == 6
    full = Rows.of([3, 3], [torch.Generator()] * 2, device="cpu")  # no padding: a plain cat and split
    assert not full.padded and rows.padded
    assert torch.equal(full.stack(first, second), torch.cat([first, second], 1))
    assert all(torch.equal(a, b) for a, b in zip(full.unstack(full.stack(first, second)), (first, second)))


@pytest.mark.parametrize("random_draws", ["torch", "lanes16"])
@pytest.mark.parametrize("name", NEURAL)
def test_a_batched_fit_reproduces_the_separate_fit_of_each_split(name: str, random_draws: str, study) -> None:
    separate, together = separate_and_together(name, small_params(random_draws), study)
    assert_same_fits(separate, together, study)
    for alone, batched in zip(separate, together):
        assert batched.loss_ == pytest.approx(alone.loss_, rel=1e-5)
        assert (batched.n_train_, batched.force_dim_, batched.device_) == (alone.n_train_, alone.force_dim_, "cpu")
        assert not batched.nets_.training
    # the splits did learn different things (their own rows and seeds)
    phrases = study[1]
    assert not np.allclose(together[0].phrase_to_force(phrases), together[1].phrase_to_force(phrases))


@pytest.mark.parametrize("name, overrides", [
    ("DMLP_B", {"DMLP_B.ce_scale": "slot_sum"}),
    ("DAE_B", {"DAE_B.ce_scale": "slot_sum", "DAE_B.contrastive": "margin", "DAE_B.margin_sign": 1.0}),
    ("DAE_S", {"DAE_S.contrastive": "margin", "DAE_S.dropout_nets": "encoders", "DAE_S.noise": 0.2}),
])
def test_the_other_loss_forms_are_reproduced_too(name: str, overrides: dict, study) -> None:
    separate, together = separate_and_together(name, small_params(**overrides), study)
    assert_same_fits(separate, together, study)


@pytest.mark.parametrize("name", NEURAL)
def test_splits_of_one_size_train_as_separate_fits_to_the_last_bits_on_the_cpu(name: str, study) -> None:
    """No padding, fp32, the CPU: the same phrases, and forces and weights equal to float32 rounding (1e-6).

    Where the CPU's batched matmul is a loop of the separate fit's matmuls the two are the same bits (AVX2); on
    other vector units its kernels may sum in another order, and the fits then part in the last bits (AVX-512:
    ~2e-7 for the DMLPs). A real difference of method, a missed draw or a wrong row, is orders of magnitude larger."""
    separate, together = separate_and_together(name, small_params(), study, rows=[(0, 36), (36, 72), (72, 108)])
    impulse, phrases = study
    for alone, batched in zip(separate, together):
        want, got = outputs(alone, impulse, phrases), outputs(batched, impulse, phrases)
        for key in want:
            if np.asarray(want[key]).dtype.kind == "f":
                np.testing.assert_allclose(got[key], want[key], rtol=1e-6, atol=1e-6, err_msg=f"{name}: {key}")
            else:
                assert np.array_equal(got[key], want[key]), f"{name}: {key}"
        for a, b in zip(alone.nets_.parameters(), batched.nets_.parameters()):
            torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-7)
        assert batched.loss_ == pytest.approx(alone.loss_, rel=1e-6)  # the value's sums run in another order


@pytest.mark.parametrize("name", ["DMLP_B", "DAE_S"])
def test_bf16_fits_together_with_fp32_weights(name: str, study) -> None:
    """bf16 autocast (emulated on a CPU without AMX: slow, so 3 epochs) runs the stacked nets too, with fp32
    weights; it agrees with separate bf16 fits (on this AVX2 CPU exactly; bf16's batched kernels are not promised
    to round as the separate ones)."""
    params = small_params(**{f"{name}.epochs": 3})
    params["train"]["precision"] = "bf16"
    with pytest.warns(RuntimeWarning, match="emulated") if not native_bf16() else contextlib.nullcontext():
        separate, together = separate_and_together(name, params, study)
    impulse, phrases = study
    for alone, batched in zip(separate, together):
        assert all(p.dtype == torch.float32 for p in batched.nets_.parameters())
        np.testing.assert_allclose(batched.phrase_to_force(phrases), alone.phrase_to_force(phrases), atol=1e-3)


@pytest.mark.parametrize("name", ["DMLP_S", "DAE_B"])
def test_a_model_fitted_together_saves_and_loads_as_one_fitted_alone(name: str, study, tmp_path) -> None:
    impulse, phrases = study
    _, together = separate_and_together(name, small_params(), study)
    loaded = load_model(save_model(together[1], tmp_path / name))
    assert loaded.params == together[1].params and loaded.device_ == "cpu"
    assert np.array_equal(loaded.phrase_to_force(phrases), together[1].phrase_to_force(phrases))
    assert loaded.force_to_phrase(impulse) == together[1].force_to_phrase(impulse)


def test_only_the_splits_of_one_model_fit_together(study) -> None:
    impulse, phrases = study
    vectors = vectors_for("DMLP_B", phrases)
    params, other = small_params(), small_params(**{"DMLP_B.lr": 0.01})
    pairs = [(impulse[:30], phrases[:30])] * 2
    mixed = [make_model(params, "DMLP_B", phrase_vectors=vectors), make_model(other, "DMLP_B", phrase_vectors=vectors)]
    with pytest.raises(ValueError, match="more than its seed"):
        fit_together(mixed, pairs)
    svm = make_model(params, "SVM_KNN", phrase_vectors=vectors)
    assert not can_fit_together(svm) and can_fit_together(mixed[0])
    with pytest.raises(ValueError, match="trains no torch nets"):
        fit_together([svm], pairs[:1])
    assert fit_together([], []) == []

"""DAE (DAE_B, DAE_S): its loss terms by hand, its layer sizes, translation on a clean synthetic study, variants."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import repo_params, synthetic_study
from forcelang import vocab
from forcelang.models import make_model
from forcelang.models.dae import info_nce, margin_contrastive
from forcelang.models.training import set_threads
from forcelang.phrases import BinaryVector, PhraseTable

Z_F = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
Z_P = np.array([[0.0, 0.5], [1.0, 1.0], [0.0, 2.0]])


def t(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a), dtype=torch.float64)


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> None:
    """One torch thread: the cores are shared, and two spinning threads on a busy machine crawl."""
    set_threads(1)


@pytest.fixture(scope="module")
def study():
    return synthetic_study()


@pytest.fixture(scope="module")
def table() -> PhraseTable:
    """Random 384-d phrase vectors stand in for SBERT: decoding only needs distinct directions in space."""
    rng = np.random.default_rng(1)
    return PhraseTable(phrases=vocab.MVV_PHRASES, vectors=rng.normal(size=(235, 384)), model="random-384")


def dae(name: str, phrases, table: PhraseTable, *, epochs: int, **overrides):
    params = repo_params(epochs=epochs)
    params[name].update(overrides)
    vectors = BinaryVector.for_data("data_words", phrases) if name == "DAE_B" else table
    return make_model(params, name, phrase_vectors=vectors)


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_margin_contrastive_matches_the_papers_sums(sign: float) -> None:
    margin, lam = 2.0, 0.5
    # squared distances d2[i, j] = ||z_f^i - z_p^j||^2, written out
    d2 = np.array(
        [
            [0.25, 2.0, 4.0],
            [1.25, 1.0, 5.0],
            [2.25, 2.0, 0.0],
        ]
    )
    assert np.allclose(((Z_F[:, None] - Z_P[None]) ** 2).sum(-1), d2)
    positive = 0.25 + 1.0 + 0.0
    # hinge max(0, 2 - d2) off the diagonal: (0, 0) | (0.75, 0) | (0, 0) -> 0.75
    negative = 0.75
    expected = (positive + sign * lam * negative) / 3
    got = margin_contrastive(t(Z_F), t(Z_P), margin=margin, lam=lam, sign=sign).item()
    assert got == pytest.approx(expected)


def test_paper_margin_form_rewards_negatives_closer_than_the_margin() -> None:
    """The sign issue documented in margin_contrastive: as written, the gradient pulls a negative pair in."""
    z_f = torch.tensor([[0.0, 0.0], [0.5, 0.0]], dtype=torch.float64, requires_grad=True)
    z_p = torch.tensor([[0.0, 0.0], [0.5, 0.0]], dtype=torch.float64)
    margin_contrastive(z_f, z_p, margin=1.0, lam=1.0, sign=-1.0).backward()
    # z_f^1 sits 0.5 from its negative z_p^0 (to its left): descending the loss moves it further left (closer)
    assert z_f.grad[1, 0] > 0


def test_info_nce_is_the_symmetric_cross_entropy_of_scaled_cosines() -> None:
    z_f = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 3.0]])
    z_p = np.array([[2.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    tau = 0.5
    fn = z_f / np.linalg.norm(z_f, axis=1, keepdims=True)
    pn = z_p / np.linalg.norm(z_p, axis=1, keepdims=True)
    s = fn @ pn.T / tau

    def ce_rows(m: np.ndarray) -> float:
        return float(np.mean(np.log(np.exp(m).sum(1)) - np.diag(m)))

    expected = 0.5 * (ce_rows(s) + ce_rows(s.T))
    assert info_nce(t(z_f), t(z_p), temperature=tau).item() == pytest.approx(expected)
    # hand check of one entry: cos(z_f^1, z_p^2) = 1 (both along (1, 1)) -> 1 / tau
    assert s[1, 2] == pytest.approx(2.0)


@pytest.mark.parametrize("name", ["DAE_B", "DAE_S"])
def test_nets_have_the_layer_sizes_of_the_params(name: str, table: PhraseTable, study) -> None:
    model = dae(name, study[1], table, epochs=1).fit(*study)
    p = model.codec.dim  # DAE_B: two slots over the study's word list; DAE_S: the table's 384

    def dense(sizes: list[int]) -> int:  # weights + biases, by hand
        return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))

    expected = (dense([768, 512, 128, 16]) + dense([16, 128, 512, 768])
                + dense([p, 512, 128, 16]) + dense([16, 128, 512, p]))
    assert sum(w.numel() for w in model.nets_.parameters()) == expected
    assert p == (2 * 10 if name == "DAE_B" else 384)  # "" + 3 modifiers + 6 directions


def test_dropout_follows_every_hidden_layer_of_all_four_nets_or_only_the_encoders(table, study) -> None:
    def dropouts(model) -> dict[str, int]:
        return {k: sum(isinstance(m, torch.nn.Dropout) for m in net) for k, net in model.nets_.named_children()}

    assert set(dropouts(dae("DAE_B", study[1], table, epochs=1).fit(*study)).values()) == {2}
    only = dropouts(dae("DAE_B", study[1], table, epochs=1, dropout_nets="encoders").fit(*study))
    assert only == {"force_encoder": 2, "force_decoder": 0, "phrase_encoder": 2, "phrase_decoder": 0}


@pytest.mark.parametrize("name", ["DAE_B", "DAE_S"])
def test_translates_both_ways_better_than_chance(name: str, table: PhraseTable, study) -> None:
    impulse, phrases = study
    test_impulse, test_phrases = synthetic_study(repeats=2, seed=7)  # fresh noise, same phrases
    model = dae(name, phrases, table, epochs=150).fit(impulse, phrases)
    predicted = model.force_to_phrase(test_impulse)
    direction_acc = np.mean([p[1] == q[1] for p, q in zip(predicted, test_phrases)])
    modifier_acc = np.mean([p[0] == q[0] for p, q in zip(predicted, test_phrases)])
    final = lambda x: x.reshape(-1, 3, 256)[:, :, -1]  # noqa: E731
    a, b = final(model.phrase_to_force(test_phrases)), final(test_impulse)
    cosine = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    assert direction_acc > 0.9, direction_acc     # chance 1/6
    assert modifier_acc > 0.8, modifier_acc       # chance 1/3
    assert np.mean(cosine) > 0.95, np.mean(cosine)


@pytest.mark.parametrize("overrides", [{"contrastive": "margin", "margin_sign": -1.0},
                                       {"contrastive": "margin", "margin_sign": 1.0, "k_t": 0.5}])
def test_variants_train(overrides: dict, table: PhraseTable, study) -> None:
    model = dae("DAE_B", study[1], table, epochs=3, **overrides).fit(*study, progress=True)
    assert np.isfinite(model.loss_)
    assert np.all(np.isfinite(model.phrase_to_force(study[1][:4])))
    assert {k: model.params[k] for k in overrides} == overrides


def test_bf16_trains_with_fp32_weights(table: PhraseTable, study) -> None:
    params = repo_params(epochs=3)
    params["train"]["precision"] = "bf16"
    model = make_model(params, "DAE_S", phrase_vectors=table).fit(*study)
    assert model.params["precision"] == "bf16" and np.isfinite(model.loss_)
    assert {w.dtype for w in model.nets_.parameters()} == {torch.float32}


def test_bad_choices_are_named(table: PhraseTable, study) -> None:
    with pytest.raises(ValueError, match="DAE_B.contrastive"):
        dae("DAE_B", study[1], table, epochs=1, contrastive="triplet")
    with pytest.raises(ValueError, match="DAE_B.dropout_nets"):
        dae("DAE_B", study[1], table, epochs=1, dropout_nets="decoders")

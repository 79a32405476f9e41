"""Each loss term of forcelang.models.losses against values computed by hand (numpy) on tiny batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forcelang.models import losses
from forcelang.phrases import SLOT

Z_F = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
Z_P = np.array([[0.0, 0.5], [1.0, 1.0], [0.0, 2.0]])


def t(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a), dtype=torch.float64)


def test_mse_is_the_mean_of_squared_differences() -> None:
    pred, target = [[1.0, 2.0], [3.0, 4.0]], [[1.0, 0.0], [0.0, 4.0]]
    assert losses.mse(t(pred), t(target)).item() == pytest.approx((0 + 4 + 9 + 0) / 4)


def test_slot_cross_entropy_sums_the_two_slot_means() -> None:
    logits = np.zeros((2, 2 * SLOT))
    logits[0, 3] = 2.0            # modifier slot, class 3 (the target) is favoured
    logits[0, SLOT + 0] = 1.0     # direction slot, class 0 favoured but the target is 5
    logits[1, SLOT + 7] = -1.0    # row 1: modifier slot uniform, direction target 7 disfavoured
    targets = np.array([[3, 5], [0, 7]])

    def ce(row: np.ndarray, k: int) -> float:
        return float(np.log(np.exp(row).sum()) - row[k])

    mod = (ce(logits[0, :SLOT], 3) + ce(logits[1, :SLOT], 0)) / 2
    dir_ = (ce(logits[0, SLOT:], 5) + ce(logits[1, SLOT:], 7)) / 2
    got = losses.slot_cross_entropy(t(logits), torch.tensor(targets)).item()
    assert got == pytest.approx(mod + dir_)
    # a uniform slot scores log(31)
    assert ce(np.zeros(SLOT), 0) == pytest.approx(np.log(31))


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
    got = losses.margin_contrastive(t(Z_F), t(Z_P), margin=margin, lam=lam, sign=sign).item()
    assert got == pytest.approx(expected)


def test_paper_margin_form_rewards_negatives_closer_than_the_margin() -> None:
    """The sign issue documented in losses.margin_contrastive: as written, the gradient pulls a negative pair in."""
    z_f = torch.tensor([[0.0, 0.0], [0.5, 0.0]], dtype=torch.float64, requires_grad=True)
    z_p = torch.tensor([[0.0, 0.0], [0.5, 0.0]], dtype=torch.float64)
    losses.margin_contrastive(z_f, z_p, margin=1.0, lam=1.0, sign=-1.0).backward()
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
    assert losses.info_nce(t(z_f), t(z_p), temperature=tau).item() == pytest.approx(expected)
    # hand check of one entry: cos(z_f^1, z_p^2) = 1 (both along (1, 1)) -> 1 / tau
    assert s[1, 2] == pytest.approx(2.0)

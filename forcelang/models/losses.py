"""Loss terms of the neural translators (SPEC §5): force MSE, per-slot cross-entropy, and both contrastive forms.

Where it sits: ``dmlp.py`` and ``dae.py`` build their training objectives from these functions; the tests check each
against numbers computed by hand. All inputs are torch tensors of shape ``(n, ...)`` (one row per trial); every
function returns a 0-d tensor.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: How the binary phrase cross-entropy is scaled (``ce_scale``): ``vector_mean`` = the authors' code, minus the mean
#: of ``Y log(softmax + 1e-9)`` over all n x (2 x words) entries, i.e. the slots' cross-entropies summed and divided
#: by the vector length; ``slot_sum`` = the two slots' cross-entropies summed (each a mean over the n trials).
PHRASE_CE_SCALES: tuple[str, ...] = ("vector_mean", "slot_sum")


def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over every element (n x 768 for a force profile)."""
    return F.mse_loss(pred, target)


def slot_cross_entropy(logits: torch.Tensor, slot_targets: torch.Tensor) -> torch.Tensor:
    """Softmax cross-entropy of each slot of the binary phrase vector, summed over the two slots (``slot_sum``).

    ``logits`` ``(n, 2 * W)``; ``slot_targets`` int64 ``(n, 2)`` = the word index within each W-word slot
    (``BinaryVector.codes``). The softmax runs over all W entries of a slot. Each slot's cross-entropy is averaged
    over the n trials.
    """
    n = logits.shape[0]
    # (n, 2W) -> (2n, W): both slots in one call; the mean over 2n rows times 2 is the sum of the two slot means.
    return 2.0 * F.cross_entropy(logits.reshape(2 * n, -1), slot_targets.reshape(2 * n))


def phrase_cross_entropy(logits: torch.Tensor, slot_targets: torch.Tensor) -> torch.Tensor:
    """The authors' phrase loss (``vector_mean``): softmax per slot, then ``-mean(Y * log(p + 1e-9))`` over all
    ``n x 2W`` entries of the one-hot target ``Y`` -- the slots' cross-entropies summed and divided by ``2W``.

    Same inputs as :func:`slot_cross_entropy`. Only the target entries of ``Y`` are non-zero, so the mean is taken
    over a gather of them rather than a dense product.
    """
    n, dim = logits.shape
    probs = F.softmax(logits.reshape(n, 2, dim // 2), dim=-1)
    picked = probs.gather(2, slot_targets.reshape(n, 2, 1))
    return -torch.log(picked + 1e-9).sum() / (n * dim)


def margin_contrastive(
    z_f: torch.Tensor, z_p: torch.Tensor, *, margin: float, lam: float, sign: float = -1.0
) -> torch.Tensor:
    """The paper's contrastive term, per anchor: ``(1/n) sum_i [ ||z_f^i - z_p^i||^2 + sign * lam * sum_{j!=i}
    max(0, m - ||z_f^i - z_p^j||^2) ]``.

    ``sign = -1`` is the paper's formula as written. Minimising it *rewards* hinge violations: the negative term
    grows when ``z_f^i`` and ``z_p^j`` come closer than the margin, so the formula pulls non-matching pairs
    together instead of pushing them apart. ``sign = +1`` is the usual contrastive loss (Hadsell, Chopra and LeCun
    2006) that the paper's text describes (negatives pushed at least ``m`` apart). The paper's double sum is
    divided by ``n`` (a constant rescaling, equivalent to ``k_z / n``) so the term does not grow with the data set
    while the MSE terms are means.
    """
    n = z_f.shape[0]
    # (n, n) squared distance of force i to phrase j, expanded so the gradient is exact at zero distance.
    d2 = (z_f.square().sum(1, keepdim=True) + z_p.square().sum(1) - 2.0 * z_f @ z_p.T).clamp(min=0.0)
    positive = torch.diagonal(d2).sum()
    hinge = torch.clamp(margin - d2, min=0.0)
    negative = hinge.sum() - torch.diagonal(hinge).sum()
    return (positive + sign * lam * negative) / n


def info_nce(z_f: torch.Tensor, z_p: torch.Tensor, *, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE (the authors' released code): cross-entropy of the cosine-similarity matrix / temperature
    against the diagonal, force->phrase and phrase->force, averaged."""
    f = F.normalize(z_f, dim=1)
    p = F.normalize(z_p, dim=1)
    labels = torch.arange(z_f.shape[0], device=z_f.device)
    # p @ f.T rather than (f @ p.T).T: the softmax of a transposed matrix would copy it first, which costs more
    # than this tiny second matmul.
    return 0.5 * (
        F.cross_entropy(f @ p.T / temperature, labels) + F.cross_entropy(p @ f.T / temperature, labels)
    )

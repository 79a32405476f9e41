"""DAE (docs/method.md §5; DAE_B, DAE_S): a force autoencoder and a phrase autoencoder that share a latent space.

Nets (``hidden = [512, 128]``, ``latent_dim = 16``, ReLU after every hidden layer, none on the latent or the output;
``F = 3 * steps`` force values, ``P`` = the binary vector's length or the SBERT dimension)::

    force_encoder:  F -> 512 -> 128 -> 16        force_decoder:  16 -> 128 -> 512 -> F
    phrase_encoder: P -> 512 -> 128 -> 16        phrase_decoder: 16 -> 128 -> 512 -> P

Dropout (``dropout``, 0.1) follows every hidden layer of all four nets (``dropout_nets: all``, the authors'
``DualAutoencoderModel``) or of the two encoders only (``dropout_nets: encoders``, the paper's text). Force inputs are
multiplied by ``U(1 - noise, 1 + noise)`` each epoch; reconstruction and translation targets are the clean inputs.

Loss per epoch (full batch), :func:`dae_loss`: ``k_r L_rec + k_z L_con + k_t L_trans`` with
``L_rec = mse(x_f, D_f(z_f)) + err(x_p, D_p(z_p))``, ``L_trans = mse(x_f, D_f(z_p)) + err(x_p, D_p(z_f))``,
``z_f = E_f(x_f)``, ``z_p = E_p(x_p)``; ``err`` is the phrase codec's error (cross-entropy per slot or MSE,
``phrase_codecs.py``); ``L_con`` is symmetric InfoNCE (``contrastive: infonce``, the authors' code) or the paper's
margin form (``contrastive: margin``, :func:`margin_contrastive`). Translation: force -> phrase is
``D_p(E_f(x))``, phrase -> force is ``D_f(E_p(x))``, without dropout or noise. :meth:`DAE.split_losses` is the same
loss for S splits trained together (``batched.py``), with :func:`split_info_nce` / :func:`split_margin_contrastive`.
"""

from __future__ import annotations

from typing import Annotated, Literal, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from annotated_types import Ge, Gt, Interval
from torch import nn

from forcelang.models import base, batched, training
from forcelang.models.phrase_codecs import CE_SCALES, phrase_codec
from forcelang.vocab import Phrase

CONTRASTIVE = ("infonce", "margin")
DROPOUT_NETS = ("all", "encoders")


class DAENets(nn.Module):
    def __init__(self, force_dim: int, phrase_dim: int, *, hidden: Sequence[int], latent_dim: int, dropout: float,
                 dropout_nets: str, random_draws: str = "torch") -> None:
        super().__init__()
        down, up = [*hidden, latent_dim], [latent_dim, *reversed(hidden)]
        decoder_dropout = dropout if dropout_nets == "all" else 0.0
        masks = dict(random_draws=random_draws)
        self.force_encoder = training.mlp([force_dim, *down], dropout=dropout, **masks)
        self.force_decoder = training.mlp([*up, force_dim], dropout=decoder_dropout, **masks)
        self.phrase_encoder = training.mlp([phrase_dim, *down], dropout=dropout, **masks)
        self.phrase_decoder = training.mlp([*up, phrase_dim], dropout=decoder_dropout, **masks)


def info_nce(z_f: torch.Tensor, z_p: torch.Tensor, *, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE (the authors' code): cross-entropy of the cosine-similarity matrix / temperature against
    the diagonal, force -> phrase and phrase -> force, averaged."""
    f, p = F.normalize(z_f, dim=1), F.normalize(z_p, dim=1)
    labels = torch.arange(len(f), device=f.device)
    # p @ f.T rather than (f @ p.T).T: softmax of a transposed matrix copies it first, which costs more.
    return 0.5 * (F.cross_entropy(f @ p.T / temperature, labels) + F.cross_entropy(p @ f.T / temperature, labels))


def split_info_nce(z_f: torch.Tensor, z_p: torch.Tensor, rows: batched.Rows, *, temperature: float) -> torch.Tensor:
    """(S,): :func:`info_nce` of each split's own rows of ``z_f``, ``z_p`` (S, R, L): the similarity matrices
    (S, R, R) leave out the padding columns (-inf), and the padding rows weigh 0 (their label is a real column)."""
    f, p = F.normalize(z_f, dim=2), F.normalize(z_p, dim=2)
    s, r = rows.mask.shape
    real = rows.mask.bool()
    labels = torch.where(real, torch.arange(r, device=f.device), 0).reshape(-1)

    def cross_entropy(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        logits = (batched.products(a, b) / temperature).masked_fill(~real[:, None, :], float("-inf"))
        return rows.sum(F.cross_entropy(logits.reshape(s * r, r), labels, reduction="none").reshape(s, r)) / rows.n

    return 0.5 * (cross_entropy(f, p) + cross_entropy(p, f))


def margin_contrastive(z_f: torch.Tensor, z_p: torch.Tensor, *, margin: float, lam: float,
                       sign: float = -1.0) -> torch.Tensor:
    """The paper's contrastive term: ``(1/n) sum_i [ ||z_f^i - z_p^i||^2 + sign * lam * sum_{j!=i}
    max(0, m - ||z_f^i - z_p^j||^2) ]``.

    ``sign = -1`` is the formula as printed; minimising it *rewards* negatives inside the margin, pulling
    non-matching pairs together. ``sign = +1`` is the usual contrastive loss (Hadsell, Chopra and LeCun 2006) the
    paper's text describes. Divided by ``n`` so the term does not grow with the data set while the MSEs are means.
    """
    # (n, n) squared distance of force i to phrase j, expanded so the gradient is exact at zero distance.
    d2 = (z_f.square().sum(1, keepdim=True) + z_p.square().sum(1) - 2.0 * z_f @ z_p.T).clamp(min=0.0)
    hinge = torch.clamp(margin - d2, min=0.0)
    negative = hinge.sum() - torch.diagonal(hinge).sum()
    return (torch.diagonal(d2).sum() + sign * lam * negative) / len(z_f)


def split_margin_contrastive(z_f: torch.Tensor, z_p: torch.Tensor, rows: batched.Rows, *, margin: float, lam: float,
                             sign: float = -1.0) -> torch.Tensor:
    """(S,): :func:`margin_contrastive` of each split's own rows of ``z_f``, ``z_p`` (S, R, L): the (S, R, R)
    distances count only pairs of two real rows."""
    d2 = (z_f.square().sum(2, keepdim=True) + z_p.square().sum(2)[:, None, :]
          - 2.0 * batched.products(z_f, z_p)).clamp(min=0.0)
    hinge = torch.clamp(margin - d2, min=0.0)
    pairs = rows.mask[:, :, None] * rows.mask[:, None, :]
    negative = (hinge * pairs).sum((1, 2)) - rows.sum(torch.diagonal(hinge, dim1=1, dim2=2))
    return (rows.sum(torch.diagonal(d2, dim1=1, dim2=2)) + sign * lam * negative) / rows.n


class DAE(base.Translator):
    """Dual autoencoder; ``phrase_vectors`` makes it DAE_B (a ``BinaryVector``) or DAE_S (a ``PhraseTable``)."""

    # The hyperparameters as params.yaml's section checks them (forcelang.params_schema), constraints included.
    def __init__(self, *, name: str, phrase_vectors: base.PhraseVectors, hidden: Sequence[Annotated[int, Ge(1)]],
                 latent_dim: Annotated[int, Ge(1)], dropout: Annotated[float, Interval(ge=0, lt=1)],
                 dropout_nets: Literal[DROPOUT_NETS], epochs: Annotated[int, Ge(1)], lr: Annotated[float, Gt(0)],
                 noise: Annotated[float, Ge(0)], k_r: float, k_z: float, k_t: float,
                 contrastive: Literal[CONTRASTIVE], temperature: Annotated[float, Gt(0)], margin: float,
                 lambda_: float, margin_sign: float, seed: int, precision: str, random_draws: str = "torch",
                 device: str = "cpu", ce_scale: Literal[CE_SCALES] | None = None) -> None:
        if contrastive not in CONTRASTIVE:
            raise ValueError(f"{name}.contrastive must be one of {CONTRASTIVE}, got {contrastive!r}")
        if dropout_nets not in DROPOUT_NETS:
            raise ValueError(f"{name}.dropout_nets must be one of {DROPOUT_NETS}, got {dropout_nets!r}")
        self.name, self.phrase_vectors = name, phrase_vectors
        self.params = dict(hidden=[int(h) for h in hidden], latent_dim=int(latent_dim), dropout=float(dropout),
                           dropout_nets=dropout_nets, epochs=int(epochs), lr=float(lr), noise=float(noise),
                           k_r=float(k_r), k_z=float(k_z), k_t=float(k_t), contrastive=contrastive,
                           temperature=float(temperature), margin=float(margin), lambda_=float(lambda_),
                           margin_sign=float(margin_sign), seed=int(seed),
                           precision=training.resolve_precision(precision, device), random_draws=random_draws,
                           device=training.check_device(device), ce_scale=ce_scale)
        self.codec = phrase_codec(phrase_vectors, ce_scale)

    def _nets(self, force_dim: int) -> DAENets:
        p = self.params
        return DAENets(force_dim, self.codec.dim, hidden=p["hidden"], latent_dim=p["latent_dim"],
                       dropout=p["dropout"], dropout_nets=p["dropout_nets"], random_draws=p["random_draws"])

    def _contrastive(self, z_f: torch.Tensor, z_p: torch.Tensor) -> torch.Tensor:
        p = self.params
        if p["contrastive"] == "infonce":
            return info_nce(z_f, z_p, temperature=p["temperature"])
        return margin_contrastive(z_f, z_p, margin=p["margin"], lam=p["lambda_"], sign=p["margin_sign"])

    def dae_loss(self, nets: DAENets, x_f: torch.Tensor, x_p: torch.Tensor, t_p: torch.Tensor) -> torch.Tensor:
        """One epoch's loss (module docstring). Each decoder runs once on the stacked ``[z_f; z_p]`` batch (rows
        ``:n`` reconstruct, rows ``n:`` translate): one GEMM per layer, and each of the 2n rows draws its own dropout
        mask, as the two separate decoder calls of the authors' code do."""
        p, n = self.params, len(x_f)
        z_f = nets.force_encoder(training.multiplicative_noise(x_f, p["noise"], p["random_draws"]))
        z_p = nets.phrase_encoder(x_p)
        out_f = nets.force_decoder(torch.cat([z_f, z_p])).float()  # bf16 autocast outputs back to fp32
        out_p = nets.phrase_decoder(torch.cat([z_p, z_f])).float()
        rec_f, trans_f = out_f.split(n)
        rec_p, trans_p = out_p.split(n)
        l_rec = F.mse_loss(rec_f, x_f) + self.codec.error(rec_p, t_p)
        l_trans = F.mse_loss(trans_f, x_f) + self.codec.error(trans_p, t_p)
        return p["k_r"] * l_rec + p["k_t"] * l_trans + p["k_z"] * self._contrastive(z_f.float(), z_p.float())

    def split_losses(self, nets: batched.StackedNets, batch: batched.SplitBatch) -> torch.Tensor:
        """(S,): :meth:`dae_loss` of each split of ``batch`` on its own rows, drawing from its own generator; each
        decoder runs on the per-split stacked ``[z_f; z_p]`` rows (``rows.stack``), as in :meth:`dae_loss`."""
        p, rows, x_f, t_p = self.params, batch.rows, batch.x_f, batch.t_p
        z_f = nets.force_encoder(rows.noise(x_f, p["noise"], p["random_draws"]), rows)
        z_p = nets.phrase_encoder(batch.x_p, rows)
        both = rows.doubled()
        rec_f, trans_f = rows.unstack(nets.force_decoder(rows.stack(z_f, z_p), both).float())
        rec_p, trans_p = rows.unstack(nets.phrase_decoder(rows.stack(z_p, z_f), both).float())
        l_rec = batched.split_mse(rec_f, x_f, rows) + self.codec.split_errors(rec_p, t_p, rows)
        l_trans = batched.split_mse(trans_f, x_f, rows) + self.codec.split_errors(trans_p, t_p, rows)
        contrastive = self._split_contrastive(z_f.float(), z_p.float(), rows)
        return p["k_r"] * l_rec + p["k_t"] * l_trans + p["k_z"] * contrastive

    def _split_contrastive(self, z_f: torch.Tensor, z_p: torch.Tensor, rows: batched.Rows) -> torch.Tensor:
        p = self.params
        if p["contrastive"] == "infonce":
            return split_info_nce(z_f, z_p, rows, temperature=p["temperature"])
        return split_margin_contrastive(z_f, z_p, rows, margin=p["margin"], lam=p["lambda_"], sign=p["margin_sign"])

    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "DAE":
        return training.fit_translator(self, impulse, phrases, self.dae_loss, progress=progress)

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        base.check_fitted(self)
        x = torch.from_numpy(base.check_impulse(impulse, force_dim=self.force_dim_))
        nets = self.nets_
        return self.codec.decode(training.predict(lambda v: nets.phrase_decoder(nets.force_encoder(v)), x).numpy())

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        base.check_fitted(self)
        nets = self.nets_
        x = self.codec.encode(phrases)
        return training.predict(lambda v: nets.force_decoder(nets.phrase_encoder(v)), x).numpy()

    save = training.save_fitted  # weights.safetensors + config.json (+ phrase_table.npz)
    load = classmethod(training.load_fitted)


MODEL = DAE  # the translator ``architecture: dae`` names in params.yaml's ``models``

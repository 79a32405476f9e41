"""DMLP (docs/method.md §5; DMLP_B, DMLP_S): two independent MLPs, one per translation direction, with no shared latent.

Nets (``hidden = [512, 128]``, nothing on the output; ``F = 3 * steps``, ``P`` = the binary vector's length or the
SBERT dimension), as the authors' ``MLPModel``::

    force_to_phrase: F -> 512 -> 128 -> P    SiLU (activation_force_to_phrase), dropout_force_to_phrase (0)
    phrase_to_force: P -> 512 -> 128 -> F    ReLU, dropout_phrase_to_force (0.1) after each hidden layer

Loss per epoch (full batch), :meth:`DMLP.dmlp_loss`: ``err(force_to_phrase(noisy x_f), x_p) +
mse(phrase_to_force(x_p), x_f)``; ``err`` is the phrase codec's error (``phrase_codecs.py``) and the force inputs are
multiplied by ``U(1 - noise, 1 + noise)`` each epoch. Both nets train in one loop on the sum of their losses, which
is the same as training them apart: they share no parameter and Adam's update is per parameter.
:meth:`DMLP.split_losses` is the same loss for S splits trained together (``batched.py``).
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
from forcelang.models.training import ACTIVATION_NAMES
from forcelang.vocab import Phrase


class DMLPNets(nn.Module):
    def __init__(self, force_dim: int, phrase_dim: int, *, hidden: Sequence[int], activation_force_to_phrase: str,
                 dropout_force_to_phrase: float, dropout_phrase_to_force: float, random_draws: str = "torch") -> None:
        super().__init__()
        self.force_to_phrase = training.mlp([force_dim, *hidden, phrase_dim], activation=activation_force_to_phrase,
                                            dropout=dropout_force_to_phrase, random_draws=random_draws)
        self.phrase_to_force = training.mlp([phrase_dim, *hidden, force_dim], dropout=dropout_phrase_to_force,
                                            random_draws=random_draws)


class DMLP(base.Translator):
    """Direct MLPs; ``phrase_vectors`` makes it DMLP_B (a ``BinaryVector``) or DMLP_S (a ``PhraseTable``)."""

    # The hyperparameters as params.yaml's section checks them (forcelang.params_schema), constraints included.
    def __init__(self, *, name: str, phrase_vectors: base.PhraseVectors, hidden: Sequence[Annotated[int, Ge(1)]],
                 activation_force_to_phrase: Literal[ACTIVATION_NAMES],
                 dropout_force_to_phrase: Annotated[float, Interval(ge=0, lt=1)],
                 dropout_phrase_to_force: Annotated[float, Interval(ge=0, lt=1)], epochs: Annotated[int, Ge(1)],
                 lr: Annotated[float, Gt(0)], noise: Annotated[float, Ge(0)], seed: int, precision: str,
                 random_draws: str = "torch", device: str = "cpu", ce_scale: Literal[CE_SCALES] | None = None) -> None:
        if activation_force_to_phrase not in training.ACTIVATIONS:
            raise ValueError(f"{name}.activation_force_to_phrase must be one of {', '.join(training.ACTIVATIONS)}, "
                             f"got {activation_force_to_phrase!r}")
        self.name, self.phrase_vectors = name, phrase_vectors
        self.params = dict(hidden=[int(h) for h in hidden], activation_force_to_phrase=activation_force_to_phrase,
                           dropout_force_to_phrase=float(dropout_force_to_phrase),
                           dropout_phrase_to_force=float(dropout_phrase_to_force), epochs=int(epochs), lr=float(lr),
                           noise=float(noise), seed=int(seed),
                           precision=training.resolve_precision(precision, device), random_draws=random_draws,
                           device=training.check_device(device), ce_scale=ce_scale)
        self.codec = phrase_codec(phrase_vectors, ce_scale)

    def _nets(self, force_dim: int) -> DMLPNets:
        p = self.params
        return DMLPNets(force_dim, self.codec.dim, hidden=p["hidden"],
                        activation_force_to_phrase=p["activation_force_to_phrase"],
                        dropout_force_to_phrase=p["dropout_force_to_phrase"],
                        dropout_phrase_to_force=p["dropout_phrase_to_force"], random_draws=p["random_draws"])

    def dmlp_loss(self, nets: DMLPNets, x_f: torch.Tensor, x_p: torch.Tensor, t_p: torch.Tensor) -> torch.Tensor:
        p = self.params
        phrase_out = nets.force_to_phrase(training.multiplicative_noise(x_f, p["noise"], p["random_draws"])).float()
        force_out = nets.phrase_to_force(x_p).float()  # bf16 autocast outputs back to fp32
        return self.codec.error(phrase_out, t_p) + F.mse_loss(force_out, x_f)

    def split_losses(self, nets: batched.StackedNets, batch: batched.SplitBatch) -> torch.Tensor:
        """(S,): :meth:`dmlp_loss` of each split of ``batch`` on its own rows, drawing from its own generator."""
        p, rows = self.params, batch.rows
        noisy = rows.noise(batch.x_f, p["noise"], p["random_draws"])
        phrase_out = nets.force_to_phrase(noisy, rows).float()
        force_out = nets.phrase_to_force(batch.x_p, rows).float()
        return self.codec.split_errors(phrase_out, batch.t_p, rows) + batched.split_mse(force_out, batch.x_f, rows)

    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "DMLP":
        return training.fit_translator(self, impulse, phrases, self.dmlp_loss, progress=progress)

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        base.check_fitted(self)
        x = torch.from_numpy(base.check_impulse(impulse, force_dim=self.force_dim_))
        return self.codec.decode(training.predict(self.nets_.force_to_phrase, x).numpy())

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        base.check_fitted(self)
        return training.predict(self.nets_.phrase_to_force, self.codec.encode(phrases)).numpy()

    save = training.save_fitted  # weights.safetensors + config.json (+ phrase_table.npz)
    load = classmethod(training.load_fitted)


MODEL = DMLP  # the translator ``architecture: dmlp`` names in params.yaml's ``models``

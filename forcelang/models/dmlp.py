"""DMLP_B and DMLP_S (SPEC §5): two independent MLPs, one per translation direction, with no shared latent.

Networks (``hidden = [512, 128]``, none on the output), as the authors' ``MLPModel``::

    force -> phrase: 768 -> 512 -> 128 -> P    SiLU (``activation_force_to_phrase``), dropout ``dropout_force_to_phrase`` (0)
    phrase -> force: P -> 512 -> 128 -> 768    ReLU, dropout ``dropout_phrase_to_force`` (0.1) after each hidden layer

``P`` = the binary vector's length (outputs are per-slot logits, loss the softmax cross-entropy scaled by
``ce_scale``) or the SBERT dimension (loss MSE). The force -> phrase net sees force inputs multiplied by
``U(1 - noise, 1 + noise)`` each epoch; the phrase -> force net is scored by MSE against the clean profile. Both nets
train in one loop on the sum of their losses, which is the same as training them apart: they share no parameter and
Adam's update is per parameter.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from forcelang.models import base, losses, training
from forcelang.models.nets import MLP, TorchTranslator
from forcelang.vocab import Phrase


class _DMLP(TorchTranslator):
    DEFAULTS = {
        "hidden": [512, 128],
        "activation_force_to_phrase": "silu",
        "dropout_force_to_phrase": 0.0,
        "dropout_phrase_to_force": 0.1,
        "ce_scale": "vector_mean",
        "epochs": 1024,
        "lr": 1e-3,
        "noise": 0.05,
        "seed": 0,
        "precision": "fp32",
    }

    def _build(self, phrase_dim: int) -> torch.nn.Module:
        hidden = [int(h) for h in self.params["hidden"]]
        return torch.nn.ModuleDict(
            {
                "force_to_phrase": MLP(
                    [base.FORCE_DIM, *hidden, phrase_dim], activation=str(self.params["activation_force_to_phrase"])
                ),
                "phrase_to_force": MLP([phrase_dim, *hidden, base.FORCE_DIM]),
            }
        )

    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "_DMLP":
        p = self.params
        fit = self._fit_inputs(impulse, phrases)
        x_f, x_p, t_p, codec, n = fit.x_f, fit.x_p, fit.t_p, fit.codec, len(fit.x_f)
        f2p, p2f = fit.nets["force_to_phrase"], fit.nets["phrase_to_force"]
        noise = training.Noise(x_f.shape, float(p["noise"]), fit.gen)
        drop_f = training.DropoutMasks([(n, h) for h in f2p.hidden_sizes], float(p["dropout_force_to_phrase"]), fit.gen)
        drop_p = training.DropoutMasks([(n, h) for h in p2f.hidden_sizes], float(p["dropout_phrase_to_force"]), fit.gen)

        def epoch_loss() -> torch.Tensor:
            phrase_out = f2p(noise(x_f), drop_f.draw()).float()
            force_out = p2f(x_p, drop_p.draw()).float()
            return codec.error(phrase_out, t_p) + losses.mse(force_out, x_f)

        self._train(fit, epoch_loss, progress=progress)
        return self

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        self._check_fitted()
        x = torch.from_numpy(base.check_impulse(impulse))
        return self._codec().decode(self._predict(self.nets_["force_to_phrase"], x))

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        self._check_fitted()
        return self._predict(self.nets_["phrase_to_force"], self._codec().encode(phrases))


class DMLP_B(_DMLP):
    """Direct MLPs on the binary phrase vector."""

    name = "DMLP_B"
    phrase_encoding = "binary"


class DMLP_S(_DMLP):
    """Direct MLPs on SBERT phrase vectors (dimension from the PhraseTable)."""

    name = "DMLP_S"
    phrase_encoding = "sbert"

"""DAE_B and DAE_S (SPEC §5): a force autoencoder and a phrase autoencoder that share a 16-d latent space.

Networks (``hidden = [512, 128]``, ``latent_dim = 16``, ReLU between layers, none on the latent or the output)::

    E_f: 768 -> 512 -> 128 -> 16        D_f: 16 -> 128 -> 512 -> 768
    E_p:   P -> 512 -> 128 -> 16        D_p: 16 -> 128 -> 512 -> P      (P = the binary vector's length, or SBERT's)

Dropout (``dropout``, 0.1) acts after the ReLU of every hidden layer of all four nets (``dropout_nets: all``, the
authors' ``DualAutoencoderModel``) or of the two encoders only (``dropout_nets: encoders``, SPEC §5's text); never
on the inputs, the latent or the outputs. Force inputs are multiplied by ``U(1 - noise, 1 + noise)`` element-wise
each epoch; reconstruction and translation targets are the clean inputs.

Loss per epoch (full batch): ``k_r L_rec + k_z L_con + k_t L_trans`` with
``L_rec = mse(x_f, D_f(z_f)) + err(x_p, D_p(z_p))``, ``L_trans = mse(x_f, D_f(z_p)) + err(x_p, D_p(z_f))``,
``z_f = E_f(x_f)``, ``z_p = E_p(x_p)``; ``err`` is the softmax cross-entropy per slot scaled by ``ce_scale`` (B) or
MSE (S); ``L_con`` is
symmetric InfoNCE (``contrastive: infonce``) or the paper's margin form (``contrastive: margin``, see
``losses.margin_contrastive`` for its sign). Each decoder runs once per epoch on the stacked ``[z_f; z_p]`` batch
(reconstruction and translation in one GEMM per layer; each of the 2n rows draws its own dropout mask, as the two
separate decoder calls of the authors' code do). Translation: force -> phrase is ``D_p(E_f(x))``,
phrase -> force is ``D_f(E_p(x))``, without dropout or noise.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from forcelang.models import base, losses, training
from forcelang.models.nets import MLP, TorchTranslator
from forcelang.vocab import Phrase

CONTRASTIVE = ("infonce", "margin")
DROPOUT_NETS = ("all", "encoders")


class _DAE(TorchTranslator):
    DEFAULTS = {
        "hidden": [512, 128],
        "latent_dim": 16,
        "dropout": 0.1,
        "dropout_nets": "all",
        "ce_scale": "vector_mean",
        "epochs": 1024,
        "lr": 1e-3,
        "noise": 0.05,
        "k_r": 1.0,
        "k_z": 1.0,
        "k_t": 1.0,
        "contrastive": "infonce",
        "temperature": 0.1,
        "margin": 1.0,
        "lambda_": 0.01,
        "margin_sign": -1.0,
        "seed": 0,
        "precision": "fp32",
    }

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        if self.params["contrastive"] not in CONTRASTIVE:
            raise ValueError(f"{self.name}.contrastive must be one of {CONTRASTIVE}, got {self.params['contrastive']!r}")
        if self.params["dropout_nets"] not in DROPOUT_NETS:
            raise ValueError(
                f"{self.name}.dropout_nets must be one of {DROPOUT_NETS}, got {self.params['dropout_nets']!r}"
            )

    def _build(self, phrase_dim: int) -> torch.nn.Module:
        hidden = [int(h) for h in self.params["hidden"]]
        latent = int(self.params["latent_dim"])
        down, up = hidden + [latent], hidden[::-1]
        return torch.nn.ModuleDict(
            {
                "force_encoder": MLP([base.FORCE_DIM, *down]),
                "force_decoder": MLP([latent, *up, base.FORCE_DIM]),
                "phrase_encoder": MLP([phrase_dim, *down]),
                "phrase_decoder": MLP([latent, *up, phrase_dim]),
            }
        )

    def _contrastive(self, z_f: torch.Tensor, z_p: torch.Tensor) -> torch.Tensor:
        p = self.params
        if p["contrastive"] == "infonce":
            return losses.info_nce(z_f, z_p, temperature=float(p["temperature"]))
        return losses.margin_contrastive(
            z_f, z_p, margin=float(p["margin"]), lam=float(p["lambda_"]), sign=float(p["margin_sign"])
        )

    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "_DAE":
        p = self.params
        fit = self._fit_inputs(impulse, phrases)
        x_f, x_p, t_p, codec, n = fit.x_f, fit.x_p, fit.t_p, fit.codec, len(fit.x_f)
        e_f, d_f, e_p, d_p = (fit.nets[k] for k in ("force_encoder", "force_decoder", "phrase_encoder", "phrase_decoder"))
        noise = training.Noise(x_f.shape, float(p["noise"]), fit.gen)
        rate = float(p["dropout"])
        drop_f = training.DropoutMasks([(n, h) for h in e_f.hidden_sizes], rate, fit.gen)
        drop_p = training.DropoutMasks([(n, h) for h in e_p.hidden_sizes], rate, fit.gen)
        decoder_rate = rate if p["dropout_nets"] == "all" else 0.0
        drop_df = training.DropoutMasks([(2 * n, h) for h in d_f.hidden_sizes], decoder_rate, fit.gen)
        drop_dp = training.DropoutMasks([(2 * n, h) for h in d_p.hidden_sizes], decoder_rate, fit.gen)
        k_r, k_z, k_t = float(p["k_r"]), float(p["k_z"]), float(p["k_t"])

        # Each decoder runs once on the stacked batch [z_f; z_p] (resp. [z_p; z_f]): rows :n reconstruct, rows n:
        # translate. With k_r == k_t (the default) the two halves are scored as one 2n batch against the doubled
        # targets: 2 * mean over 2n rows = the sum of the two n-row means, and no split/cat runs in backward.
        joint = k_r == k_t
        x_f2, t_p2 = torch.cat([x_f, x_f]), torch.cat([t_p, t_p])

        def epoch_loss() -> torch.Tensor:
            z_f = e_f(noise(x_f), drop_f.draw())
            z_p = e_p(x_p, drop_p.draw())
            out_f = d_f(torch.cat([z_f, z_p]), drop_df.draw()).float()  # bf16 autocast outputs back to fp32
            out_p = d_p(torch.cat([z_p, z_f]), drop_dp.draw()).float()
            l_con = k_z * self._contrastive(z_f.float(), z_p.float())
            if joint:
                return k_r * 2.0 * (losses.mse(out_f, x_f2) + codec.error(out_p, t_p2)) + l_con
            rec_f, trans_f = out_f.split(n)
            rec_p, trans_p = out_p.split(n)
            l_rec = losses.mse(rec_f, x_f) + codec.error(rec_p, t_p)
            l_trans = losses.mse(trans_f, x_f) + codec.error(trans_p, t_p)
            return k_r * l_rec + k_t * l_trans + l_con

        self._train(fit, epoch_loss, progress=progress)
        return self

    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        self._check_fitted()
        x = torch.from_numpy(base.check_impulse(impulse))
        out = self._predict(lambda v: self.nets_["phrase_decoder"](self.nets_["force_encoder"](v)), x)
        return self._codec().decode(out)

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        self._check_fitted()
        x = self._codec().encode(phrases)
        return self._predict(lambda v: self.nets_["force_decoder"](self.nets_["phrase_encoder"](v)), x)


class DAE_B(_DAE):
    """Dual autoencoder on the binary phrase vector."""

    name = "DAE_B"
    phrase_encoding = "binary"


class DAE_S(_DAE):
    """Dual autoencoder on SBERT phrase vectors (dimension from the PhraseTable)."""

    name = "DAE_S"
    phrase_encoding = "sbert"

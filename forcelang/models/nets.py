"""Building blocks of the four neural translators: the MLP, the two phrase codecs, and the torch model base.

Where it sits: ``dmlp.py`` and ``dae.py`` assemble their networks from :class:`MLP`, encode/decode phrases through a
:class:`PhraseCodec` (binary one-hot for ``*_B``, SBERT vectors from a ``PhraseTable`` for ``*_S``), and inherit
params handling, ``save`` and ``load`` from :class:`TorchTranslator`. Saved state is plain files: ``weights.safetensors``
(the torch state dict), ``config.json`` (for ``*_B`` with the binary vector's word list), and for ``*_S`` the phrase
table as ``phrase_table.npz`` so a loaded model decodes without SBERT.
"""

from __future__ import annotations

import abc
import math
import os
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from forcelang import phrases as ph
from forcelang import vocab
from forcelang.models import base, losses, training
from forcelang.vocab import Phrase

WEIGHTS_FILE = "weights.safetensors"


ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {"relu": F.relu, "silu": F.silu}


class MLP(torch.nn.Module):
    """Linear layers ``sizes[0] -> ... -> sizes[-1]`` with ``activation`` (ReLU or SiLU) after every layer but the
    last.

    ``masks`` (one per hidden layer, shapes ``(n, sizes[i + 1])``) multiply the hidden activations after their
    activation: that is where dropout acts (``nn.Sequential(Linear, ReLU, Dropout, ...)`` in the authors' code).
    """

    def __init__(self, sizes: Sequence[int], activation: str = "relu") -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {activation!r}")
        self.sizes = tuple(int(s) for s in sizes)
        self.activation = activation
        self._act = ACTIVATIONS[activation]
        # skip_init: the weights are drawn by reset() from the fit's own generator, not the global RNG.
        self.layers = torch.nn.ModuleList(
            torch.nn.utils.skip_init(torch.nn.Linear, a, b) for a, b in pairwise(self.sizes)
        )

    def reset(self, gen: torch.Generator) -> None:
        """nn.Linear's default distribution, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases."""
        with torch.no_grad():
            for layer in self.layers:
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.uniform_(-bound, bound, generator=gen)
                layer.bias.uniform_(-bound, bound, generator=gen)

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return self.sizes[1:-1]

    def forward(self, x: torch.Tensor, masks: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = F.linear(x, layer.weight, layer.bias)
            if i < last:
                x = self._act(x)
                if masks is not None:
                    x = x * masks[i]
        return x


def parameter_count(sizes: Sequence[int]) -> int:
    """Weights + biases of an :class:`MLP` with these layer sizes."""
    return sum(a * b + b for a, b in pairwise(sizes))


# ---------------------------------------------------------------- phrase codecs
class PhraseCodec(abc.ABC):
    """How a model sees phrases: input vectors, training targets, the error between them, and decoding."""

    dim: int

    @abc.abstractmethod
    def encode(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        """float32 (n, dim) network inputs."""

    @abc.abstractmethod
    def targets(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        """What :meth:`error` compares a network output with."""

    @abc.abstractmethod
    def error(self, output: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """The phrase error of SPEC §5 (cross-entropy per slot or MSE)."""

    @abc.abstractmethod
    def decode(self, output: np.ndarray) -> list[Phrase]:
        """Phrases from (n, dim) network outputs."""


class BinaryCodec(PhraseCodec):
    """The binary phrase vector (:class:`forcelang.phrases.BinaryVector`); outputs are per-slot logits scored by
    softmax cross-entropy, scaled as ``ce_scale`` says (``losses.PHRASE_CE_SCALES``)."""

    def __init__(self, vector: ph.BinaryVector, ce_scale: str) -> None:
        if ce_scale not in losses.PHRASE_CE_SCALES:
            raise ValueError(f"ce_scale must be one of {', '.join(losses.PHRASE_CE_SCALES)}, got {ce_scale!r}")
        self.vector = vector
        self.ce_scale = ce_scale
        self.dim = vector.dim

    def encode(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        return torch.from_numpy(self.vector.encode(phrases))

    def targets(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        return torch.from_numpy(self.vector.training_codes(phrases))

    def error(self, output: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        if self.ce_scale == "vector_mean":
            return losses.phrase_cross_entropy(output, targets)
        return losses.slot_cross_entropy(output, targets)

    def decode(self, output: np.ndarray) -> list[Phrase]:
        return self.vector.decode(output)


class SbertCodec(PhraseCodec):
    """SBERT vectors of the phrases' MVV renderings; outputs are scored by MSE and decoded to the nearest MVV phrase.

    A phrase outside the MVV (e.g. a modifier with no direction) uses its rendering's row when the table holds one.
    """

    def __init__(self, table: ph.PhraseTable) -> None:
        self.table = table
        self.dim = table.dim

    def encode(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        phrases = [tuple(p) for p in phrases]
        mvv = set(vocab.MVV_PHRASES)
        inside = [i for i, p in enumerate(phrases) if p in mvv]
        outside = [i for i, p in enumerate(phrases) if p not in mvv]
        out = np.empty((len(phrases), self.dim), dtype=np.float32)
        if inside:
            out[inside] = self.table.vectors_for([phrases[i] for i in inside])
        if outside:
            out[outside] = self.table.vectors_for_texts([self.table.text(phrases[i]) for i in outside])
        return torch.from_numpy(out)

    def targets(self, phrases: Sequence[Phrase]) -> torch.Tensor:
        return self.encode(phrases)

    def error(self, output: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return losses.mse(output, targets)

    def decode(self, output: np.ndarray) -> list[Phrase]:
        return self.table.nearest(output)


# ---------------------------------------------------------------- torch translator base
@dataclass(frozen=True)
class FitInputs:
    """What one fit starts from: force inputs ``x_f`` (n, 768), phrase inputs ``x_p`` and targets ``t_p``."""

    x_f: torch.Tensor
    x_p: torch.Tensor
    t_p: torch.Tensor
    codec: "PhraseCodec"
    gen: torch.Generator
    nets: torch.nn.ModuleDict


class TorchTranslator(base.Translator):
    """Params, codec, save and load shared by DMLP and DAE; subclasses build ``nets_`` and define the loss."""

    #: params.yaml keys of this model and their defaults (SPEC §5); ``lambda`` is spelled ``lambda_`` in Python.
    DEFAULTS: ClassVar[Mapping[str, Any]]

    def __init__(
        self, *, phrase_table: ph.PhraseTable | None = None, binary: ph.BinaryVector | None = None, **params: Any
    ) -> None:
        unknown = sorted(set(params) - set(self.DEFAULTS))
        if unknown:
            raise TypeError(f"{self.name}: unknown params {unknown}; expected some of {sorted(self.DEFAULTS)}")
        self.params = {**self.DEFAULTS, **params}
        self.phrase_table = phrase_table
        #: The ``*_B`` models' phrase vector; None until fit (then the training phrases' ``data_words``).
        self.binary = binary
        if self.phrase_encoding == "sbert" and phrase_table is None:
            raise ValueError(
                f"{self.name} needs a PhraseTable (data/processed/phrase_embeddings.npz from the embed stage)"
            )

    @classmethod
    def from_params(
        cls,
        params: Mapping[str, Any],
        *,
        phrase_table: ph.PhraseTable | None = None,
        binary: ph.BinaryVector | None = None,
    ) -> "TorchTranslator":
        """Build from a ``params.yaml`` section (keys as in the YAML, ``lambda`` included)."""
        kwargs = {("lambda_" if k == "lambda" else k): v for k, v in params.items()}
        return cls(phrase_table=phrase_table, binary=binary, **kwargs)

    # ---- pieces subclasses use
    def _codec(self) -> PhraseCodec:
        if self.phrase_encoding == "sbert":
            return SbertCodec(self.phrase_table)
        return BinaryCodec(self.binary, self.params["ce_scale"])

    @abc.abstractmethod
    def _build(self, phrase_dim: int) -> torch.nn.Module:
        """The untrained networks (a ModuleDict) for this phrase dimension."""

    def _fit_inputs(self, impulse: np.ndarray, phrases: Sequence[Phrase]) -> "FitInputs":
        """Checked training pairs as tensors, the phrase codec, the fit's generator and freshly initialised nets."""
        impulse, phrases = base.check_pairs(impulse, phrases)
        if self.phrase_encoding == "binary" and self.binary is None:
            self.binary = ph.BinaryVector.for_data("data_words", phrases)
        codec = self._codec()
        gen = training.generator(self.params["seed"])
        nets = self._build(codec.dim)
        for net in nets.values():
            net.reset(gen)
        return FitInputs(x_f=torch.from_numpy(impulse), x_p=codec.encode(phrases), t_p=codec.targets(phrases),
                         codec=codec, gen=gen, nets=nets)

    def _train(self, fit: "FitInputs", epoch_loss: Callable[[], torch.Tensor], *, progress: bool) -> None:
        """Minimise ``epoch_loss`` over ``fit.nets`` with the model's optimiser params; sets the learned state."""
        p = self.params
        self.loss_ = training.train(
            fit.nets, epoch_loss, epochs=int(p["epochs"]), lr=float(p["lr"]), precision=p["precision"],
            progress=progress, desc=self.name,
        )
        self.nets_ = fit.nets
        self.phrase_dim_ = fit.codec.dim
        self.n_train_ = len(fit.x_f)

    def _check_fitted(self) -> None:
        if not hasattr(self, "nets_"):
            raise RuntimeError(f"{self.name} is not fitted: call fit() or load() first")

    def _predict(self, net: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> np.ndarray:
        with torch.inference_mode():
            return net(x).numpy()

    # ---- interface
    @property
    def config(self) -> dict[str, Any]:
        params = {("lambda" if k == "lambda_" else k): v for k, v in self.params.items()}
        config: dict[str, Any] = {
            "name": self.name,
            "phrase_encoding": self.phrase_encoding,
            "params": {k: list(v) if isinstance(v, tuple) else v for k, v in params.items()},
            "versions": base.library_versions(),
        }
        if hasattr(self, "nets_"):
            config["dims"] = {"force": base.FORCE_DIM, "phrase": self.phrase_dim_}
            config["n_train"] = self.n_train_
            config["final_loss"] = self.loss_
        if self.phrase_table is not None:
            config["phrase_model"] = self.phrase_table.model
        if self.binary is not None:
            config["binary"] = self.binary.config
        return config

    def save(self, path: str | os.PathLike) -> None:
        self._check_fitted()
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().contiguous() for k, v in self.nets_.state_dict().items()}
        save_file(state, str(path / WEIGHTS_FILE), metadata={"name": self.name})
        if self.phrase_table is not None:
            self.phrase_table.save_npz(path / base.PHRASE_TABLE_FILE)
        base.write_config(path, self.config)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TorchTranslator":
        path = Path(path)
        config = base.read_config(path, expect=cls.name)
        table = None
        if cls.phrase_encoding == "sbert":
            table_file = path / base.PHRASE_TABLE_FILE
            if not table_file.is_file():
                raise FileNotFoundError(f"{table_file}: missing (an {cls.name} folder keeps its phrase table)")
            table = ph.PhraseTable.from_npz(table_file)
        binary = ph.BinaryVector.from_config(config["binary"]) if "binary" in config else None
        if cls.phrase_encoding == "binary" and binary is None:
            raise ValueError(f"{path / base.CONFIG_FILE}: a {cls.name} config must hold its binary vector ('binary')")
        model = cls.from_params(config["params"], phrase_table=table, binary=binary)
        nets = model._build(int(config["dims"]["phrase"]))
        nets.load_state_dict(load_file(str(path / WEIGHTS_FILE)))
        nets.eval()
        model.nets_ = nets
        model.phrase_dim_ = int(config["dims"]["phrase"])
        model.n_train_ = int(config["n_train"])
        model.loss_ = float(config["final_loss"])
        return model

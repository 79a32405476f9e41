"""What the two neural architectures (DMLP, DAE) share: the MLP, the seeded full-batch Adam loop, the input noise,
and their files (``weights.safetensors`` + ``config.json``).

Where it sits: ``dmlp.py`` and ``dae.py`` build their nets from :func:`mlp`, describe one epoch's loss as a closure
and hand it to :func:`fit_full_batch`; the stages call :func:`set_threads` once from ``train.threads``. Everything
here is standard torch (``nn.Linear`` with its default init, ``nn.Dropout``, fused ``Adam``); a fit draws every
random number (init, noise, dropout) from torch's generator seeded with the model's ``seed`` inside
:func:`seeded`, which restores the caller's random state afterwards.
"""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from itertools import pairwise
from pathlib import Path
from typing import Callable, Iterator, Sequence

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from forcelang.models import base
from forcelang.progress import bar

PRECISIONS = ("fp32", "bf16")  # what a fit runs in; train.precision may also say auto (resolve_precision)
PRECISION_SETTINGS = ("auto", *PRECISIONS)
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "silu": nn.SiLU}
WEIGHTS_FILE = "weights.safetensors"
BAR_EVERY = 16  # epochs between progress-bar updates (each reads the loss back, a sync point)


def lanes16(shape: torch.Size | tuple[int, ...]) -> torch.Tensor:
    """int16 tensor of ``shape``, uniform over all 65536 values: four lanes of each 64-bit word of torch's seeded
    generator (one ``random_`` call per tensor; ``bernoulli_`` and ``uniform_`` draw one number per element)."""
    n = math.prod(shape)
    words = torch.empty((n + 3) // 4, dtype=torch.int64).random_(-2 ** 63, 2 ** 63 - 1)
    return words.view(torch.int16)[:n].view(shape)


class LaneDropout(nn.Dropout):
    """``nn.Dropout`` whose masks come from :func:`lanes16`: a unit is kept when its lane is at or above
    ``round(p * 65536)`` of the 65536 lane values, so the drop probability is ``p`` rounded to 1/65536
    (0.1 -> 0.1000061). On the AVX2 machine of bench/bench_train.py a 756 x 512 mask takes 1.4 ms against 3.1 ms for
    ``nn.Dropout``'s ``bernoulli_``, whose draws were 14-17 % of a DAE epoch."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = lanes16(x.shape) >= round(self.p * 65536) - 32768
        return x * keep * (1.0 / (1.0 - self.p))


#: ``train.random_draws``: how dropout masks and noise factors are drawn (both from the model's seeded generator).
RANDOM_DRAWS: dict[str, type[nn.Dropout]] = {"torch": nn.Dropout, "lanes16": LaneDropout}


def mlp(sizes: Sequence[int], *, activation: str = "relu", dropout: float = 0.0,
        random_draws: str = "torch") -> nn.Sequential:
    """``Linear(sizes[0], sizes[1]) -> activation -> Dropout -> ... -> Linear(sizes[-2], sizes[-1])``: the activation
    and dropout follow every hidden layer, never the output (``nn.Sequential(Linear, ReLU, Dropout, ...)`` as the
    authors' code). ``random_draws`` (``train.random_draws``): ``torch`` (``nn.Dropout``) or ``lanes16``
    (:class:`LaneDropout`)."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {activation!r}")
    if not 0.0 <= float(dropout) < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    if random_draws not in RANDOM_DRAWS:
        raise ValueError(f"train.random_draws must be one of {', '.join(RANDOM_DRAWS)}, got {random_draws!r}")
    layers: list[nn.Module] = []
    for a, b in pairwise(int(s) for s in sizes):
        layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
        if dropout:
            layers.append(RANDOM_DRAWS[random_draws](float(dropout)))
    return nn.Sequential(*layers[: -2 if dropout else -1])  # the output layer has neither


def multiplicative_noise(x: torch.Tensor, level: float, random_draws: str = "torch") -> torch.Tensor:
    """``x * U(1 - level, 1 + level)`` element-wise (the force inputs' augmentation, redrawn every epoch);
    ``random_draws="lanes16"`` takes the factors from :func:`lanes16` (65536 evenly spaced levels)."""
    if level <= 0:
        return x
    if random_draws == "lanes16":
        return x * (lanes16(x.shape).to(x.dtype).add_(0.5).mul_(level / 32768.0).add_(1.0))
    return x * torch.empty_like(x).uniform_(1.0 - level, 1.0 + level)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Run a fit on torch's CPU generator seeded with ``seed``; the caller's random state is restored afterwards."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


def native_bf16() -> str | None:
    """The CPU feature that runs bfloat16 matmuls natively (``"AMX"``, ``"AVX512-BF16"``), or None: without one,
    oneDNN emulates bf16 and a bf16 fit is far slower than fp32 (measured on an AVX2-only AMD EPYC: a 378x768 @
    768x512 matmul at 1.1 GFLOP/s in bf16 against 93 in fp32)."""
    if torch.cpu._is_amx_tile_supported():
        return "AMX"
    if torch.cpu._is_avx512_bf16_supported():
        return "AVX512-BF16"
    return None


def resolve_precision(setting: str) -> str:
    """The precision a fit runs in for ``train.precision`` = ``setting``: ``auto`` is bf16 where the CPU has
    native bf16 matmuls (:func:`native_bf16`), else fp32; ``fp32`` and ``bf16`` are taken as they are."""
    if setting not in PRECISION_SETTINGS:
        raise ValueError(f"train.precision must be one of {', '.join(PRECISION_SETTINGS)}, got {setting!r}")
    if setting == "auto":
        return "bf16" if native_bf16() else "fp32"
    if setting == "bf16" and not native_bf16():
        warnings.warn("train.precision: bf16 on a CPU without AMX or AVX512-BF16: bfloat16 matmuls are emulated "
                      "here and a fit runs many times slower than in fp32 (train.precision: auto picks fp32 here)",
                      RuntimeWarning, stacklevel=2)
    return setting


def set_threads(n: int) -> None:
    """Torch intra-op threads (and inter-op threads, which torch only lets a process set once)."""
    n = int(n)
    if n < 1:
        raise ValueError(f"train.threads must be a positive integer, got {n}")
    torch.set_num_threads(n)
    # set_num_interop_threads raises once any parallel work has run; the intra-op setting is what matters here.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(n)


def fit_full_batch(
    nets: nn.Module,
    epoch_loss: Callable[[], torch.Tensor],
    *,
    epochs: int,
    lr: float,
    precision: str = "fp32",
    progress: bool = False,
    desc: str = "fit",
) -> float:
    """Minimise ``epoch_loss()`` (one full-batch loss per call) with Adam for ``epochs`` steps; returns the last loss.

    ``precision="bf16"`` runs the forward pass under CPU bfloat16 autocast (matmuls on AMX where the CPU has it)
    while the weights, gradients and Adam state stay float32.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if int(epochs) < 1:
        raise ValueError(f"epochs must be a positive integer, got {epochs}")
    nets.train()
    optimizer = torch.optim.Adam(nets.parameters(), lr=float(lr), fused=True)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")
    loss = torch.zeros(())
    with bar(total=int(epochs), desc=desc, unit="epoch", disable=None if progress else True) as pbar:
        for epoch in range(1, int(epochs) + 1):
            with autocast:
                loss = epoch_loss()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if progress and (epoch % BAR_EVERY == 0 or epoch == epochs):
                pbar.set_postfix(loss=f"{loss.item():.4g}", refresh=False)
                pbar.update(epoch - pbar.n)
    nets.eval()
    return float(loss.detach())


def fit_translator(model, impulse, phrases, loss: Callable[..., torch.Tensor], *, progress: bool):
    """Fit a DMLP or DAE: check the pairs, encode them with the model's codec, build its nets (``model._nets``) and
    minimise ``loss(nets, x_f, x_p, t_p)`` with :func:`fit_full_batch`, every draw from the model's ``seed``; sets
    the learned state (``nets_``, ``force_dim_``, ``n_train_``, ``loss_``) and returns the model."""
    impulse, phrases = base.check_pairs(impulse, phrases)
    x_f, x_p, t_p = torch.from_numpy(impulse), model.codec.encode(phrases), model.codec.targets(phrases)
    p = model.params
    with seeded(p["seed"]):
        nets = model._nets(x_f.shape[1])
        model.loss_ = fit_full_batch(nets, lambda: loss(nets, x_f, x_p, t_p), epochs=p["epochs"], lr=p["lr"],
                                     precision=p["precision"], progress=progress, desc=model.name)
    model.nets_, model.force_dim_, model.n_train_ = nets, x_f.shape[1], len(x_f)
    return model


def predict(net: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> "torch.Tensor":
    """``net(x)`` without gradients (the nets are in eval mode after a fit: no dropout)."""
    with torch.inference_mode():
        return net(x).float()


def save_weights(nets: nn.Module, path: str | os.PathLike) -> None:
    state = {k: v.detach().contiguous() for k, v in nets.state_dict().items()}
    save_file(state, str(Path(path) / WEIGHTS_FILE))


def load_weights(nets: nn.Module, path: str | os.PathLike) -> nn.Module:
    """``nets`` (built with the saved sizes) holding the weights of folder ``path``, in eval mode."""
    nets.load_state_dict(load_file(str(Path(path) / WEIGHTS_FILE)))
    return nets.eval()


def save_fitted(model: base.Translator, path: str | os.PathLike) -> None:
    """Save a fitted DMLP or DAE (``nets_``, ``params``, ``force_dim_``, ``n_train_``, ``loss_``) into folder
    ``path``: ``weights.safetensors`` + ``config.json`` (+ ``phrase_table.npz`` for an SBERT model). The
    architecture recorded is the model's module name (``dae`` for ``forcelang/models/dae.py``)."""
    base.check_fitted(model)
    Path(path).mkdir(parents=True, exist_ok=True)
    save_weights(model.nets_, path)
    architecture = type(model).__module__.rsplit(".", 1)[-1]
    base.save_config(model, path, architecture=architecture, params=model.params, force_dim=model.force_dim_,
                     n_train=model.n_train_, final_loss=model.loss_)


def load_fitted(cls: type[base.Translator], path: str | os.PathLike) -> base.Translator:
    """The ``cls`` model :func:`save_fitted` wrote into folder ``path``; predicts exactly as the saved one."""
    config = base.read_config(path)
    model = cls(name=config["name"], phrase_vectors=base.load_phrase_vectors(path, config), **config["params"])
    model.nets_ = load_weights(model._nets(int(config["force_dim"])), path)
    model.force_dim_, model.n_train_, model.loss_ = int(config["force_dim"]), config["n_train"], config["final_loss"]
    return model

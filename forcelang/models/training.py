"""What the two neural architectures (DMLP, DAE) share: the MLP, the seeded full-batch Adam loop, the input noise,
the device, and their files (``weights.safetensors`` + ``config.json``).

Where it sits: ``dmlp.py`` and ``dae.py`` build their nets from :func:`mlp`, describe one epoch's loss as a closure
and hand it to :func:`fit_full_batch`; the stages call :func:`set_threads` once from ``train.threads``. Everything
here is standard torch (``nn.Linear`` with its default init, ``nn.Dropout``, fused ``Adam``); a fit draws every
random number (init, noise, dropout) from torch's generator seeded with the model's ``seed`` inside
:func:`seeded`, which restores the caller's random state afterwards.

Devices (``train.device``, :func:`resolve_device`): the nets are built and initialised on the CPU (so a CUDA fit
starts from the CPU fit's weights), trained on the device, and moved back to the CPU, where they predict and are
saved. On the device, noise and dropout masks come from the device's generator, drawn by the same calls
(``uniform_``, ``bernoulli_``, ``random_``) as on the CPU; :class:`BernoulliDropout` is ``nn.Dropout`` on the CPU
and the same ``bernoulli_`` draw elsewhere (CUDA's ``nn.Dropout`` runs a fused kernel with other draws). That is
what lets ``batched.py`` reproduce a fit per split with a generator per split: every draw is one of these calls.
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
ACTIVATION_NAMES = ("relu", "silu")  # a literal, so that params.yaml's check reads it without importing torch
ACTIVATIONS: dict[str, type[nn.Module]] = dict(zip(ACTIVATION_NAMES, (nn.ReLU, nn.SiLU)))
WEIGHTS_FILE = "weights.safetensors"
BAR_EVERY = 16  # epochs between progress-bar updates (each reads the loss back, a sync point)
DEVICE_SETTINGS = ("auto", "cpu", "cuda")  # train.device; auto: cuda where torch sees a CUDA device, else cpu


def lanes16(shape: torch.Size | tuple[int, ...], *, device: torch.device | str | None = None,
            generator: torch.Generator | None = None) -> torch.Tensor:
    """int16 tensor of ``shape``, uniform over all 65536 values: four lanes of each 64-bit word of torch's seeded
    generator (one ``random_`` call per tensor; ``bernoulli_`` and ``uniform_`` draw one number per element), or of
    ``generator`` (on ``device``)."""
    n = math.prod(shape)
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-2 ** 63, 2 ** 63 - 1,
                                                                                 generator=generator)
    return words.view(torch.int16)[:n].view(shape)


class LaneDropout(nn.Dropout):
    """``nn.Dropout`` whose masks come from :func:`lanes16`: a unit is kept when its lane is at or above
    ``round(p * 65536)`` of the 65536 lane values, so the drop probability is ``p`` rounded to 1/65536
    (0.1 -> 0.1000061). On the AVX2 machine of bench/bench_train.py a 756 x 512 mask takes 1.4 ms against 3.1 ms for
    ``nn.Dropout``'s ``bernoulli_``, whose draws were 14-17 % of a DAE epoch."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = lanes16(x.shape, device=x.device) >= lane_threshold(self.p)
        return x * keep * (1.0 / (1.0 - self.p))


def lane_threshold(p: float) -> int:
    """:class:`LaneDropout` keeps a unit whose int16 lane is at or above this value."""
    return round(p * 65536) - 32768


class BernoulliDropout(nn.Dropout):
    """``nn.Dropout`` (``train.random_draws: torch``) that draws its mask alike on every device: on the CPU it is
    ``nn.Dropout`` itself, whose CPU code is ``x * empty_like(x).bernoulli_(1 - p).div_(1 - p)``; on another device
    it runs that line on the device's generator (CUDA's ``nn.Dropout`` runs a fused kernel whose masks a fit with
    one generator per split could not draw)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" or not self.training or self.p == 0.0:
            return super().forward(x)
        return x * torch.empty_like(x).bernoulli_(1.0 - self.p).div_(1.0 - self.p)


#: ``train.random_draws``: how dropout masks and noise factors are drawn (both from the model's seeded generator).
RANDOM_DRAWS: dict[str, type[nn.Dropout]] = {"torch": BernoulliDropout, "lanes16": LaneDropout}


def mlp(sizes: Sequence[int], *, activation: str = "relu", dropout: float = 0.0,
        random_draws: str = "torch") -> nn.Sequential:
    """``Linear(sizes[0], sizes[1]) -> activation -> Dropout -> ... -> Linear(sizes[-2], sizes[-1])``: the activation
    and dropout follow every hidden layer, never the output (``nn.Sequential(Linear, ReLU, Dropout, ...)`` as the
    authors' code). ``random_draws`` (``train.random_draws``): ``torch`` (:class:`BernoulliDropout`, ``nn.Dropout``
    on the CPU) or ``lanes16`` (:class:`LaneDropout`)."""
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
    return x * noise_factor(x.shape, level, random_draws, dtype=x.dtype, device=x.device)


def noise_factor(shape: torch.Size | tuple[int, ...], level: float, random_draws: str, *, dtype: torch.dtype,
                 device: torch.device | str, generator: torch.Generator | None = None,
                 out: torch.Tensor | None = None) -> torch.Tensor:
    """The factors :func:`multiplicative_noise` multiplies by (``level > 0``), drawn from ``generator`` (default:
    the device's default generator); into ``out`` (of ``shape``, contiguous) where given."""
    if random_draws == "lanes16":
        lanes = lanes16(shape, device=device, generator=generator)
        factor = lanes.to(dtype).add_(0.5).mul_(level / 32768.0).add_(1.0)
        return factor if out is None else out.copy_(factor)
    out = torch.empty(shape, dtype=dtype, device=device) if out is None else out
    return out.uniform_(1.0 - level, 1.0 + level, generator=generator)


@contextlib.contextmanager
def seeded(seed: int, device: str = "cpu") -> Iterator[None]:
    """Run a fit on torch's generators seeded with ``seed`` (the CPU's, and ``device``'s when it is a CUDA device);
    the caller's random state is restored afterwards."""
    devices = [torch.device(device)] if torch.device(device).type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(int(seed))
        yield


def draw_generator(device: str) -> torch.Generator:
    """A generator on ``device`` in the state of that device's default generator now: inside :func:`seeded`, after
    the nets are built, it draws what the rest of the fit would draw (CPU: the init has advanced the stream; CUDA:
    the init ran on the CPU, so the device's stream is where ``manual_seed`` left it)."""
    device = torch.device(device)
    generator = torch.Generator(device=device)
    generator.set_state(torch.get_rng_state() if device.type == "cpu" else torch.cuda.get_rng_state(device))
    return generator


def check_device(setting: str) -> str:
    """``setting`` when it is a ``train.device`` value (resolved only when a fit runs: a model fitted on a GPU loads
    anywhere), else a ``ValueError``."""
    if setting not in DEVICE_SETTINGS:
        raise ValueError(f"train.device must be one of {', '.join(DEVICE_SETTINGS)}, got {setting!r}")
    return setting


def resolve_device(setting: str) -> str:
    """The device a fit runs on for ``train.device`` = ``setting``: ``auto`` is ``cuda`` where torch sees a CUDA
    device, else ``cpu``; ``cuda`` without one is a ``ValueError`` saying so."""
    if check_device(setting) == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if setting == "cuda" and not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ValueError(f"train.device: cuda, but torch {torch.__version__} ({build}) sees no CUDA device on this "
                         "machine; set train.device: auto (cuda where there is one) or cpu")
    return setting


def resolve_batched(setting: str | bool, device: str) -> bool:
    """Whether an evaluation stage fits a model's splits together (``batched.py``) for ``train.batched`` =
    ``setting`` on the resolved ``device``: ``auto`` is on for ``cuda``, off for ``cpu``."""
    if setting != "auto" and not isinstance(setting, bool):
        raise ValueError(f"train.batched must be auto, true or false, got {setting!r}")
    return device == "cuda" if setting == "auto" else bool(setting)


def native_bf16() -> str | None:
    """The CPU feature that runs bfloat16 matmuls natively (``"AMX"``, ``"AVX512-BF16"``), or None: without one,
    oneDNN emulates bf16 and a bf16 fit is far slower than fp32 (measured on an AVX2-only AMD EPYC: a 378x768 @
    768x512 matmul at 1.1 GFLOP/s in bf16 against 93 in fp32)."""
    if torch.cpu._is_amx_tile_supported():
        return "AMX"
    if torch.cpu._is_avx512_bf16_supported():
        return "AVX512-BF16"
    return None


def resolve_precision(setting: str, device: str = "cpu") -> str:
    """The precision a fit runs in for ``train.precision`` = ``setting`` on ``train.device`` = ``device``: ``auto``
    is bf16 where the CPU has native bf16 matmuls (:func:`native_bf16`) or, on a CUDA device, where the GPU has
    bf16 (``torch.cuda.is_bf16_supported``), else fp32; ``fp32`` and ``bf16`` are taken as they are."""
    if setting not in PRECISION_SETTINGS:
        raise ValueError(f"train.precision must be one of {', '.join(PRECISION_SETTINGS)}, got {setting!r}")
    cuda = device == "cuda" or device == "auto" and torch.cuda.is_available()
    if setting == "auto":
        if cuda:
            resolve_device("cuda")  # a clear error where there is none
            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        return "bf16" if native_bf16() else "fp32"
    if setting == "bf16" and not cuda and not native_bf16():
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

    ``precision="bf16"`` runs the forward pass under bfloat16 autocast on the nets' device (on the CPU, matmuls on
    AMX where it has it) while the weights, gradients and Adam state stay float32.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if int(epochs) < 1:
        raise ValueError(f"epochs must be a positive integer, got {epochs}")
    nets.train()
    optimizer = torch.optim.Adam(nets.parameters(), lr=float(lr), fused=True)
    device_type = next(nets.parameters()).device.type
    autocast = torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bf16")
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


def encode_pairs(model, impulse, phrases) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The checked training pairs as the model's tensors: ``x_f`` float32 (n, F), ``x_p`` (n, P) and the phrase
    targets ``t_p`` (its codec's)."""
    impulse, phrases = base.check_pairs(impulse, phrases)
    return torch.from_numpy(impulse), model.codec.encode(phrases), model.codec.targets(phrases)


def fit_translator(model, impulse, phrases, loss: Callable[..., torch.Tensor], *, progress: bool):
    """Fit a DMLP or DAE: check the pairs, encode them with the model's codec, build its nets (``model._nets``) and
    minimise ``loss(nets, x_f, x_p, t_p)`` with :func:`fit_full_batch` on the model's ``device``, every draw from
    the model's ``seed``; sets the learned state (``nets_`` on the CPU, ``force_dim_``, ``n_train_``, ``loss_``,
    ``device_``) and returns the model."""
    x_f, x_p, t_p = encode_pairs(model, impulse, phrases)
    p = model.params
    device = resolve_device(p["device"])
    with seeded(p["seed"], device):
        nets = model._nets(x_f.shape[1]).to(device)  # built on the CPU: the same init on every device
        on_device = [t.to(device) for t in (x_f, x_p, t_p)]
        model.loss_ = fit_full_batch(nets, lambda: loss(nets, *on_device), epochs=p["epochs"], lr=p["lr"],
                                     precision=p["precision"], progress=progress, desc=model.name)
    model.nets_, model.force_dim_, model.n_train_, model.device_ = nets.cpu(), x_f.shape[1], len(x_f), device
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
    """Save a fitted DMLP or DAE (``nets_``, ``params``, ``force_dim_``, ``n_train_``, ``loss_``, ``device_``) into
    folder ``path``: ``weights.safetensors`` + ``config.json`` (+ ``phrase_table.npz`` for an SBERT model). The
    architecture recorded is the model's module name (``dae`` for ``forcelang/models/dae.py``)."""
    base.check_fitted(model)
    Path(path).mkdir(parents=True, exist_ok=True)
    save_weights(model.nets_, path)
    architecture = type(model).__module__.rsplit(".", 1)[-1]
    base.save_config(model, path, architecture=architecture, params=model.params, force_dim=model.force_dim_,
                     n_train=model.n_train_, final_loss=model.loss_, device=model.device_)


def load_fitted(cls: type[base.Translator], path: str | os.PathLike) -> base.Translator:
    """The ``cls`` model :func:`save_fitted` wrote into folder ``path``; predicts exactly as the saved one."""
    config = base.read_config(path)
    model = cls(name=config["name"], phrase_vectors=base.load_phrase_vectors(path, config), **config["params"])
    model.nets_ = load_weights(model._nets(int(config["force_dim"])), path)
    model.force_dim_, model.n_train_, model.loss_ = int(config["force_dim"]), config["n_train"], config["final_loss"]
    model.device_ = config.get("device", "cpu")  # where it was fitted (folders saved before train.device: the CPU)
    return model

"""The batched trainer (``train.batched``): S fits of one neural model, one per split, trained together as one
stacked model, each split ending as its own separate fit (:func:`~forcelang.models.training.fit_translator`) would.

Where it sits: an evaluation stage with the batched path on (``forcelang.evaluate``) builds one model per missing
split (their seeds differ) and calls :func:`fit_together`; a model class takes part by having a method
``split_losses(nets, batch)`` (``dmlp.py``, ``dae.py``) that returns its separate fit's loss for every split, shape
(S,), each over that split's own rows. Afterwards each model holds its own nets (on the CPU) and predicts, saves
and loads exactly like a model fitted alone.

How it reproduces the separate fit of each split:

- init: split s's nets are built by ``model._nets`` under ``seeded(seed_s)``, as in its separate fit. They stay
  split s's parameters (:class:`StackedNets` only runs them): each forward stacks the k-th ``nn.Linear`` of the S
  nets into a weight (S, out, in) and a bias (S, out) and runs them by ``baddbmm`` on (S, R, in) batches.
- random draws: right after split s's init, the generator's state is taken into a generator of split s's own
  (:func:`~forcelang.models.training.draw_generator`, on the training device). Each of split s's draws (the input
  noise, then every dropout mask in forward order, each epoch) comes from it, by the same call on the same shape as
  in the separate fit, so it is the same numbers.
- rows: the S training sets are padded to the largest, R rows: ``x_f`` (S, R, F), ``x_p`` (S, R, P); split s's rows
  are its first n_s (:class:`Rows`). Every loss term sums over the split's own rows and divides by its own count
  (:meth:`Rows.sum`), so padding changes nothing. The DAE decoders' stacked batch ``[z_f; z_p]`` is packed per split
  as its 2 n_s rows, then padding (:meth:`Rows.stack`), as the separate fit stacks it.
- optimiser: the objective is the sum of the S losses, so split s's weights get the gradient of split s's loss
  only; one fused Adam steps every split's own parameter tensors, with the lr, betas, eps and step count of the
  separate fit: each split's own moments and the update of its own Adam.

On the CPU, in fp32, splits of one size (the in-distribution setting) train as their separate fits to the last bits,
and bit for bit where the CPU's ``bmm`` is a loop of ``mm`` calls (vector units differ here), since :func:`linear` and :func:`products` make the calls, and the bias sums,
that the separate fit's ``nn.Linear`` and similarity matrices make, forward and backward. Splits of different sizes,
bf16 and a GPU's batched kernels may sum in another order: float rounding, which Adam (dividing each gradient by its
own size) grows over the epochs, so ``train.batched`` is a result param, as ``train.threads`` is. The per-split
loops over the draws keep each split's calls as its separate fit makes them; they launch S small kernels per draw,
which a GPU absorbs.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from forcelang.models import training
from forcelang.vocab import Phrase


@dataclass(frozen=True)
class Rows:
    """Where S splits' rows lie in a padded (S, R, ...) batch, and what draws each split's random numbers: split s's
    rows are its first ``counts[s]``, in the order of its separate fit; ``generators[s]`` is its generator."""

    counts: tuple[int, ...]
    generators: tuple[torch.Generator, ...]
    mask: torch.Tensor  # (S, R) float32: 1 on a split's own rows, 0 on padding
    n: torch.Tensor  # (S,) float32: the counts

    @classmethod
    def of(cls, counts: Sequence[int], generators: Sequence[torch.Generator], *, device: str,
           size: int | None = None) -> "Rows":
        size = max(counts) if size is None else size
        n = torch.tensor(list(counts), dtype=torch.float32, device=device)
        mask = (torch.arange(size, device=device) < n[:, None]).float()
        return cls(tuple(int(c) for c in counts), tuple(generators), mask, n)

    @property
    def size(self) -> int:
        """R, the padded row count."""
        return self.mask.shape[1]

    @functools.cached_property
    def padded(self) -> bool:
        """Whether any split has fewer than R rows."""
        return min(self.counts) < self.size

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        """(S,): each split's sum of ``values`` (S, R, ...) over its own rows (padding rows weigh 0)."""
        if self.padded:
            values = values * self.mask.reshape(*self.mask.shape, *[1] * (values.dim() - 2))
        return values.flatten(1).sum(1)

    # ---- the draws, each split's from its generator, by the calls of training.py on the split's own rows
    def noise(self, x: torch.Tensor, level: float, random_draws: str) -> torch.Tensor:
        """``training.multiplicative_noise`` of every split's rows of ``x`` (S, R, F)."""
        if level <= 0:
            return x
        factor = torch.empty_like(x)
        for s, (count, generator) in enumerate(zip(self.counts, self.generators)):
            training.noise_factor((count, *x.shape[2:]), level, random_draws, dtype=x.dtype, device=x.device,
                                  generator=generator, out=factor[s, :count])
            factor[s, count:] = 0.0
        return x * factor

    def dropout(self, x: torch.Tensor, module: nn.Dropout) -> torch.Tensor:
        """``module(x)`` (a :class:`~forcelang.models.training.BernoulliDropout` or ``LaneDropout`` in training
        mode) of every split's rows of ``x`` (S, R, d), in the module's own arithmetic."""
        p = module.p
        if isinstance(module, training.LaneDropout):
            keep = torch.zeros(x.shape, dtype=torch.bool, device=x.device)
            for s, (count, generator) in enumerate(zip(self.counts, self.generators)):
                lanes = training.lanes16((count, *x.shape[2:]), device=x.device, generator=generator)
                keep[s, :count] = lanes >= training.lane_threshold(p)
            return x * keep * (1.0 / (1.0 - p))
        noise = torch.empty_like(x)  # nn.Dropout on the CPU: x * empty_like(x).bernoulli_(1 - p).div_(1 - p)
        for s, (count, generator) in enumerate(zip(self.counts, self.generators)):
            noise[s, :count].bernoulli_(1.0 - p, generator=generator)
            noise[s, count:] = 0.0
        return x * noise.div_(1.0 - p)

    # ---- the DAE decoders' stacked batch
    def doubled(self) -> "Rows":
        """The rows of :meth:`stack`'s (S, 2R, ...) batch: split s's first 2 n_s, drawn by the same generators."""
        return Rows.of([2 * c for c in self.counts], self.generators, device=self.mask.device, size=2 * self.size)

    def stack(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        """(S, 2R, d): split s's rows of ``first`` then its rows of ``second`` (both (S, R, d)), then padding: the
        separate fit's ``torch.cat([first, second])`` in each split's first 2 n_s rows."""
        both = torch.cat([first, second], 1)  # (S, 2R, d): split s's second rows start at R
        if not self.padded:
            return both
        return both.flatten(0, 1).index_select(0, self._stacked_rows).view(both.shape)

    def unstack(self, both: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The inverse of :meth:`stack` on an output (S, 2R, d): its rows from ``first`` and from ``second``, each
        (S, R, d) with split s's in its first n_s rows (the separate fit's ``split(n)``)."""
        size = self.size
        if not self.padded:
            return both.split(size, dim=1)  # backward: one cat, as the separate fit's split(n)
        second = both.flatten(0, 1).index_select(0, self._second_rows)
        return both[:, :size], second.view(len(self.counts), size, *both.shape[2:])

    @functools.cached_property
    def _stacked_rows(self) -> torch.Tensor:
        """(S * 2R,) int64: the row of ``cat([first, second], 1).flatten(0, 1)`` behind each row of :meth:`stack`
        (split s: its n_s first rows, its n_s second rows from R on, then its row 0 as padding)."""
        size, device = self.size, self.mask.device
        i, n = torch.arange(2 * size, device=device), self.n.long()[:, None]
        within = torch.where(i < n, i, torch.where(i < 2 * n, size + i - n, 0))
        return (within + 2 * size * torch.arange(len(self.counts), device=device)[:, None]).reshape(-1)

    @functools.cached_property
    def _second_rows(self) -> torch.Tensor:
        """(S * R,) int64: the rows of a :meth:`stack`-ed output (flattened) that came from ``second``, per split
        from its row n_s on (clamped into the split's 2R rows for its padding)."""
        size, device = self.size, self.mask.device
        within = (self.n.long()[:, None] + torch.arange(size, device=device)).clamp(max=2 * size - 1)
        return (within + 2 * size * torch.arange(len(self.counts), device=device)[:, None]).reshape(-1)


class StackedMLP(nn.Module):
    """S nets of one :func:`~forcelang.models.training.mlp` structure run as one on (S, R, d) batches. The
    parameters stay the S nets' own (so each has its own Adam state, updated as in its separate fit, and the
    trained nets are the splits' models); every forward stacks each layer's S weights (S, out, in) and biases
    (S, out) and runs them by :func:`linear`."""

    def __init__(self, nets: Sequence[nn.Sequential]) -> None:
        super().__init__()
        shapes = {tuple((type(m), getattr(m, "weight", torch.empty(0)).shape) for m in net) for net in nets}
        if len(shapes) != 1:
            raise ValueError("batched: the nets of the splits differ in structure (one model's params, seeds aside)")
        self.nets = nn.ModuleList(nets)
        # per position: the index of a linear layer, or the activation / dropout module (the same for every split)
        self.steps: list[int | nn.Module] = [i if isinstance(m, nn.Linear) else m for i, m in enumerate(nets[0])]

    def forward(self, x: torch.Tensor, rows: Rows) -> torch.Tensor:
        """(S, R, in) -> (S, R, out); in training mode each dropout draws every split's mask from its generator."""
        for step in self.steps:
            if isinstance(step, int):
                weight = torch.stack([net[step].weight for net in self.nets])
                x = linear(x, weight, torch.stack([net[step].bias for net in self.nets]))
            elif isinstance(step, nn.Dropout):
                x = rows.dropout(x, step) if self.training and step.p > 0 else x
            else:
                x = step(x)
        return x


class StackedNets(nn.Module):
    """The S splits' nets of one architecture (``DMLPNets``, ``DAENets``) run as one: each child ``nn.Sequential``
    as a :class:`StackedMLP` of the same name (``nets.force_encoder(x, rows)``); its parameters are the S nets'."""

    def __init__(self, nets: Sequence[nn.Module]) -> None:
        super().__init__()
        for name, _ in nets[0].named_children():
            self.add_module(name, StackedMLP([getattr(net, name) for net in nets]))


@dataclass(frozen=True)
class SplitBatch:
    """The S splits' training pairs, padded to R rows with zeros: ``x_f`` float32 (S, R, F), ``x_p`` (S, R, P),
    ``t_p`` the codec's targets (S, R, ...) (a binary model's word indices: 0 on padding), and their ``rows``."""

    x_f: torch.Tensor
    x_p: torch.Tensor
    t_p: torch.Tensor
    rows: Rows


class _Products(torch.autograd.Function):
    """``a @ b^T`` per split with ``mm``'s backward (``grad_b = grad^T @ a``, ``mm_mat2_backward`` for the
    transposed operand), where ``bmm``'s would be ``(a^T @ grad)^T``: the same sums in another order, a rounding
    difference that Adam, dividing each gradient by its own size, grows over the epochs."""

    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(a, b)
        return torch.bmm(a, b.transpose(1, 2))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a, b = ctx.saved_tensors
        return torch.bmm(grad, b), torch.bmm(grad.transpose(1, 2), a)


class _Linear(torch.autograd.Function):
    """``baddbmm(bias, x, weight^T)`` whose backward runs, per split, the products ``nn.Linear``'s ``addmm``
    backward runs (``grad @ W``, ``grad^T @ x``) and sums each split's bias gradient over its own rows alone (a
    reduction over dim 1 of (S, R, out) rounds some columns otherwise)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        grad_x = grad.bmm(weight) if ctx.needs_input_grad[0] else None
        return grad_x, grad.transpose(1, 2).bmm(x), torch.stack([g.sum(0) for g in grad])


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """(S, R, out): ``x`` (S, R, in) @ ``weight`` (S, out, in)^T + ``bias`` (S, out), each split as its
    ``nn.Linear``. On the CPU in fp32 through :class:`_Linear`, so that splits of one size get the separate fits'
    gradients bit for bit (the CPU's ``bmm`` is a loop of ``mm``); on a GPU or under bf16 autocast plain
    ``baddbmm``, one kernel, whose batched products round otherwise anyway."""
    if x.device.type != "cpu" or torch.is_autocast_enabled(x.device.type):
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
    return _Linear.apply(x, weight, bias)


def products(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(S, R, R): ``a[s] @ b[s].T`` for ``a``, ``b`` (S, R, d), computed (forward and backward) as the separate
    fit's ``a @ b.T`` is on each split (the DAE's similarity and distance matrices); under bf16 autocast plain
    ``bmm`` (autocast casts it)."""
    if torch.is_autocast_enabled(a.device.type):
        return torch.bmm(a, b.transpose(1, 2))
    return _Products.apply(a, b)


def split_mse(output: torch.Tensor, target: torch.Tensor, rows: Rows) -> torch.Tensor:
    """(S,): ``F.mse_loss`` of each split's own rows of ``output`` and ``target`` (S, R, d)."""
    return rows.sum((output - target).square()) / (rows.n * output.shape[2])


def pad(tensors: Sequence[torch.Tensor], size: int, device: str) -> torch.Tensor:
    """(S, size, ...) on ``device``: ``tensors[s]`` (n_s, ...) in the first n_s rows of s, zeros after."""
    out = torch.zeros((len(tensors), size, *tensors[0].shape[1:]), dtype=tensors[0].dtype, device=device)
    for s, t in enumerate(tensors):
        out[s, : len(t)] = t.to(device)
    return out


def can_fit_together(model: Any) -> bool:
    """Whether ``model`` (a translator or its class) takes part in :func:`fit_together` (a neural one)."""
    return callable(getattr(model, "split_losses", None))


def check_together(models: Sequence[Any]) -> None:
    """``models`` must be one architecture with one params section, seeds aside, and phrase vectors of one shape."""
    first = models[0]
    if not can_fit_together(first):
        raise ValueError(f"batched: {first.name} ({type(first).__name__}) trains no torch nets")
    same = lambda m: {k: v for k, v in m.params.items() if k != "seed"}  # noqa: E731
    for model in models[1:]:
        if type(model) is not type(first) or same(model) != same(first) or model.codec.dim != first.codec.dim:
            raise ValueError(f"batched: {model.name} differs from {first.name} in more than its seed; only the "
                             "splits of one model train together")


def fit_together(models: Sequence[Any], pairs: Sequence[tuple[np.ndarray, Sequence[Phrase]]], *,
                 progress: bool = False, desc: str | None = None) -> list[Any]:
    """Fit ``models[s]`` on ``pairs[s]`` (impulse, phrases) for every s, as one stacked model (module docstring) on
    the models' ``device``. Each model ends fitted as by its own ``fit``: ``nets_`` (on the CPU), ``force_dim_``,
    ``n_train_``, ``loss_`` (its own last loss), ``device_``. Returns the models."""
    if len(models) != len(pairs):
        raise ValueError(f"batched: {len(models)} models but {len(pairs)} training sets")
    if not models:
        return []
    check_together(models)
    first, p = models[0], models[0].params
    device = training.resolve_device(p["device"])
    encoded = [training.encode_pairs(model, *pair) for model, pair in zip(models, pairs)]
    if len({x_f.shape[1] for x_f, _, _ in encoded}) != 1:
        raise ValueError("batched: the splits' impulses differ in width")
    nets, generators = [], []
    for model, (x_f, _, _) in zip(models, encoded):
        with training.seeded(model.params["seed"], device):
            nets.append(model._nets(x_f.shape[1]))  # the separate fit's init, on the CPU
            generators.append(training.draw_generator(device))
    stacked = StackedNets(nets).to(device)  # moves the splits' nets: they are what it trains
    rows = Rows.of([len(x_f) for x_f, _, _ in encoded], generators, device=device)
    batch = SplitBatch(*(pad([e[i] for e in encoded], rows.size, device) for i in range(3)), rows=rows)
    last: list[torch.Tensor] = []

    def epoch_loss() -> torch.Tensor:
        losses = first.split_losses(stacked, batch)  # (S,)
        last[:] = [losses]
        return losses.sum()

    training.fit_full_batch(stacked, epoch_loss, epochs=p["epochs"], lr=p["lr"], precision=p["precision"],
                            progress=progress, desc=desc or f"{first.name} x{len(models)}")
    for model, net, (x_f, _, _), loss in zip(models, nets, encoded, last[0].detach().cpu().tolist()):
        model.nets_, model.force_dim_, model.n_train_, model.loss_ = net.cpu().eval(), x_f.shape[1], len(x_f), loss
        model.device_ = device
    return list(models)

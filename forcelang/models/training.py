"""The full-batch training loop shared by DMLP and DAE, with its seeding, threads, noise and dropout buffers.

Where it sits: ``dmlp.py`` and ``dae.py`` describe one epoch's loss as a closure and hand it to :func:`train`; the
stages call :func:`set_threads` once from ``train.threads``. Speed matters (a grid runs hundreds of 1024-epoch fits
on one thread per process), so the per-epoch work avoids Python-side cost: random noise and dropout masks are drawn
in place into buffers allocated once, Adam is the fused implementation, gradients are dropped rather than zeroed,
and the loss is read back only when the progress bar updates (every 16 epochs). Every random draw comes from one
local ``torch.Generator`` seeded by the model's ``seed``, so a fit never touches (or depends on) global RNG state.
"""

from __future__ import annotations

import contextlib
import math
from typing import Callable, Iterable, Sequence

import torch

from forcelang.progress import bar

PRECISIONS = ("fp32", "bf16")
BAR_EVERY = 16  # epochs between progress-bar updates (each reads the loss back)


def set_threads(n: int) -> None:
    """Torch intra-op threads (and inter-op threads, which torch only lets a process set once)."""
    n = int(n)
    if n < 1:
        raise ValueError(f"train.threads must be a positive integer, got {n}")
    torch.set_num_threads(n)
    # set_num_interop_threads raises once any parallel work has run; the intra-op setting is what matters here.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(n)


def generator(seed: int) -> torch.Generator:
    """A CPU generator for every random draw of one fit (init, noise, dropout)."""
    return torch.Generator().manual_seed(int(seed))


class _Lanes:
    """Uniform random 16-bit integers, four per 64-bit Mersenne-Twister draw.

    Why: a float ``uniform_`` / ``bernoulli_`` costs one draw and a conversion per element, which made noise and
    dropout ~12 % of a DAE epoch; four lanes per draw and integer-to-float arithmetic cost a fraction of that.
    """

    def __init__(self, numel: int, gen: torch.Generator) -> None:
        self._gen = gen
        self._bits = torch.empty((numel + 3) // 4, dtype=torch.int64)
        self.lanes = self._bits.view(torch.int16)[:numel]  # signed, uniform on [-32768, 32767]

    def draw(self) -> torch.Tensor:
        self._bits.random_(-(2**63), 2**63 - 1, generator=self._gen)
        return self.lanes


class Noise:
    """Multiplicative input noise: ``x * U(1 - level, 1 + level)`` element-wise, redrawn on each call.

    The uniform factor is quantised to 65536 evenly spaced values ``1 + level * (k + 0.5) / 32768``, k a random
    16-bit integer (a step of 1.5e-6 for level 0.05), symmetric about 1.
    """

    def __init__(self, shape: Sequence[int], level: float, gen: torch.Generator) -> None:
        self._level = float(level)
        self._shape = tuple(int(d) for d in shape)
        if self._level > 0:
            self._lanes = _Lanes(math.prod(self._shape), gen)
            self._buf = torch.empty(self._shape)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self._level <= 0:
            return x
        step = self._level / 32768
        factor = self._buf.view(-1).copy_(self._lanes.draw()).mul_(step).add_(1.0 + 0.5 * step)
        return x * factor.view(self._shape)


class DropoutMasks:
    """Inverted-dropout masks (0 or ``1 / keep``) for a fixed set of activation shapes, redrawn in place.

    Drawn from 16-bit lanes (see :class:`_Lanes`), each kept when below ``round(keep * 2**16)``: the keep
    probability is ``round(keep * 65536) / 65536`` (0.899994 for dropout 0.1) and the scale its exact inverse, so
    the masks stay unbiased.
    """

    def __init__(self, shapes: Iterable[Sequence[int]], p: float, gen: torch.Generator) -> None:
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {p}")
        self._masks: list[torch.Tensor] | None = None
        if p == 0:
            return
        shapes = [tuple(int(d) for d in s) for s in shapes]
        sizes = [math.prod(s) for s in shapes]
        kept = round((1.0 - float(p)) * 65536)
        self._threshold = kept - 32768
        self._scale = 65536 / kept
        self._lanes = _Lanes(sum(sizes), gen)
        self._flat = torch.empty(sum(sizes))
        self._masks = [m.view(s) for m, s in zip(torch.split(self._flat, sizes), shapes)]

    def draw(self) -> list[torch.Tensor] | None:
        """Fresh masks (``None`` when ``p == 0``). The previous epoch's graph is freed by then, so reuse is safe."""
        if self._masks is None:
            return None
        torch.lt(self._lanes.draw(), self._threshold, out=self._flat).mul_(self._scale)
        return self._masks


def train(
    module: torch.nn.Module,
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
    module.train()
    optimizer = torch.optim.Adam(module.parameters(), lr=float(lr), fused=True)
    autocast = (
        (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if precision == "bf16" else contextlib.nullcontext
    )
    kwargs = {} if progress else {"disable": True}
    loss = torch.zeros(())
    with bar(total=int(epochs), desc=desc, unit="epoch", **kwargs) as pbar:
        for epoch in range(1, int(epochs) + 1):
            with autocast():
                loss = epoch_loss()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if progress and (epoch % BAR_EVERY == 0 or epoch == epochs):
                pbar.set_postfix(loss=f"{loss.item():.4g}", refresh=False)
                pbar.update(epoch - pbar.n)
    module.eval()
    return float(loss.detach())

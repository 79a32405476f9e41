"""Benchmark: one fit of each translator at the paper's settings, this project's trainer beside a plain loop.

Run from the repo root::

    python -m bench.bench_train [--epochs 1024] [--models DAE_S DAE_B ...] [--precision fp32 bf16] [--threads 1]
                                [--random-draws lanes16] [--reference-threads 2] [--no-reference]

Models: those ``params.yaml`` declares (``models``), each built from its params section (``--epochs`` overrides
``epochs``). Data: ``paths.profiles`` + ``paths.index`` (+ ``paths.phrase_embeddings``) when they exist, else a
synthetic set of the same shape (420 ramps along random MVV directions over ``preprocess.steps`` instants, random
384-d phrase vectors). For every model it prints seconds per fit and, for the neural ones (``dmlp``, ``dae``),
achieved GFLOP/s of

- ``ours fp32`` / ``ours bf16``: the model's own ``fit`` (``train.precision`` fp32 / bf16) on ``--threads`` threads
  (``ours fp32 lanes16``: with ``train.random_draws: lanes16``, where ``--random-draws`` asks for it);
- ``plain``: the same nets (``nn.Sequential`` of ``nn.Linear`` / activation / ``nn.Dropout``, same seed and loss
  terms) trained by a loop as one writes it first, on ``--reference-threads`` threads.

Our trainer is plain torch too, so the two differ only in the loop: ours uses fused Adam (``fused=True``; plain:
torch's default, the multi-tensor ``foreach`` Adam), calls ``zero_grad(set_to_none=True)`` (plain: ``zero_grad()``,
which sets the grads to None as well since torch 2.0), reads the loss back only every 16 epochs and only with a
progress bar (never in these fits; once at the end; plain: ``loss.item()`` every epoch), runs each DAE decoder
once on the stacked ``2n`` batch ``[z_f; z_p]`` (plain: twice on ``n`` rows, once per input), and wraps the
forward pass in an autocast context (enabled for bf16 only).

- ``bare fp32`` / ``bare bf16``: the hardware's figure for the same work, the *bare chain*: the model's layers as
  plain ``addmm`` + ReLU steps on the same shapes (DAE: encoders on ``n`` rows, decoders on the stacked ``2n``), in
  the same precision (bf16: the same autocast), a mean-square loss, backward and a fused Adam step, and nothing
  else (no dropout, noise, phrase loss, contrastive term or progress). ``of bare`` is ours' GFLOP/s over the bare
  chain's (the target: >= 0.80).

FLOPs are counted from the layer sizes only: ``2 * in * out`` per sample per linear layer forward, times 3 for
forward + backward (nothing subtracted, e.g. for the first layer's unneeded input gradient); the DAE decoders run on
``2n`` rows (reconstruction + translation), the encoders on ``n``. Every run is timed ``--repeats`` times, round
robin over the runs of a model, and the best is printed (a slow spell of a shared machine then hits every run
alike). GFLOP/s use wall time; ``cpu s/fit`` is the process CPU time (all threads), steadier than wall time on a
shared machine. Timings on a shared machine are noisy.
"""

from __future__ import annotations

import copy
import time
from itertools import pairwise
from pathlib import Path
from typing import Any, Callable, List, Mapping, Optional

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
import typer

from forcelang import io, vocab
from forcelang.models import declared, make_model, phrase_vectors, spec
from forcelang.models.base import PhraseVectors, Translator
from forcelang.models.dmlp import DMLP
from forcelang.models.training import multiplicative_noise, native_bf16, seeded, set_threads
from forcelang.phrases import PhraseTable

try:
    from bench import _cli
except ModuleNotFoundError:  # run as a file, python bench/bench_train.py
    import _cli  # type: ignore[no-redef]

NEURAL = ("dmlp", "dae")  # the architectures with a torch training loop (and a plain reference for it)
SYNTHETIC_TRIALS, SYNTHETIC_DIM = 420, 384


def load_data(params: Mapping[str, Any]) -> tuple[np.ndarray, list[vocab.Phrase], PhraseTable, str]:
    paths = params["paths"]
    if Path(paths["profiles"]).is_file() and Path(paths["phrase_embeddings"]).is_file():
        impulse = io.load_npz(paths["profiles"])["impulse"]
        index = pd.read_parquet(paths["index"], columns=["modifier", "direction"])
        table = PhraseTable.from_npz(paths["phrase_embeddings"])
        return impulse, list(zip(index["modifier"], index["direction"])), table, str(Path(paths["profiles"]).parent)
    n, steps, duration = SYNTHETIC_TRIALS, int(params["preprocess"]["steps"]), float(params["preprocess"]["duration"])
    rng = np.random.default_rng(0)
    phrases = [vocab.MVV_PHRASES[i] for i in rng.integers(0, len(vocab.MVV_PHRASES) - 1, n)]
    t = np.linspace(duration / steps, duration, steps)
    ramps = rng.uniform(0.2, 2.0, (n, 1)) * np.clip(t / rng.uniform(0.5, 3.0, (n, 1)), 0, 1)
    impulse = np.stack([vocab.direction_vector(d)[:, None] * r[None] for (_, d), r in zip(phrases, ramps)])
    table = PhraseTable(phrases=vocab.MVV_PHRASES, vectors=rng.normal(size=(len(vocab.MVV_PHRASES), SYNTHETIC_DIM)),
                        model=f"random-{SYNTHETIC_DIM}")
    return impulse.reshape(n, 3 * steps).astype(np.float32), phrases, table, f"synthetic ({n} x {3 * steps})"


def layer_sizes(architecture: str, section: Mapping[str, Any], f: int, p: int) -> tuple[list[list[int]], ...]:
    """(nets run on n rows, nets run on 2n rows) for ``f`` force values and ``p`` phrase values."""
    hidden = [int(h) for h in section["hidden"]]
    if architecture == "dmlp":
        return [[f, *hidden, p], [p, *hidden, f]], []
    down, up = [*hidden, int(section["latent_dim"])], [int(section["latent_dim"]), *reversed(hidden)]
    return [[f, *down], [p, *down]], [[*up, f], [*up, p]]


def flops_per_epoch(architecture: str, section: Mapping[str, Any], f: int, p: int, n: int) -> float:
    once, twice = layer_sizes(architecture, section, f, p)
    macs = lambda nets: sum(a * b for sizes in nets for a, b in pairwise(sizes))  # noqa: E731
    return 3 * 2 * (n * macs(once) + 2 * n * macs(twice))


def build(params: Mapping[str, Any], name: str, vectors: PhraseVectors, *, epochs: int | None = None,
          precision: str | None = None, random_draws: str | None = None) -> Translator:
    """Model ``name`` from its params section, with ``epochs`` / ``train.precision`` / ``train.random_draws``
    overridden where given."""
    run = copy.deepcopy(dict(params))
    if epochs is not None and "epochs" in run[name]:
        run[name]["epochs"] = epochs
    if precision is not None:
        run["train"]["precision"] = precision
    if random_draws is not None:
        run["train"]["random_draws"] = random_draws
    return make_model(run, name, phrase_vectors=vectors)


def timed_fit(fit) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) of ``fit()``."""
    start, cpu = time.perf_counter(), time.process_time()
    fit()
    return time.perf_counter() - start, time.process_time() - cpu


# ---------------------------------------------------------------- the plain reference loop
def plain_fit(model: Translator, impulse: np.ndarray, phrases: list[vocab.Phrase]) -> tuple[float, float]:
    """Train ``model``'s nets (its own architecture, seed and loss terms) with the loop one writes first, the way
    the authors' code trains; ``model`` is left fitted (it predicts with those nets). Returns the timing."""
    codec, p = model.codec, model.params
    x_f, x_p, t_p = torch.from_numpy(impulse), codec.encode(phrases), codec.targets(phrases)
    with seeded(p["seed"]):
        nets = model._nets(x_f.shape[1])
        if isinstance(model, DMLP):
            def loss_fn() -> torch.Tensor:
                return model.dmlp_loss(nets, x_f, x_p, t_p)
        else:
            def loss_fn() -> torch.Tensor:  # each decoder called once per input, as the authors' code does
                z_f, z_p = nets.force_encoder(multiplicative_noise(x_f, p["noise"])), nets.phrase_encoder(x_p)
                rec = F.mse_loss(nets.force_decoder(z_f), x_f) + codec.error(nets.phrase_decoder(z_p), t_p)
                trans = F.mse_loss(nets.force_decoder(z_p), x_f) + codec.error(nets.phrase_decoder(z_f), t_p)
                return p["k_r"] * rec + p["k_t"] * trans + p["k_z"] * model._contrastive(z_f, z_p)
        optimizer = torch.optim.Adam(nets.parameters(), lr=p["lr"])
        nets.train()

        def loop() -> None:
            for _ in range(p["epochs"]):
                optimizer.zero_grad()
                loss = loss_fn()
                loss.backward()
                optimizer.step()
                loss.item()
        timing = timed_fit(loop)
    nets.eval()
    model.nets_, model.force_dim_, model.n_train_, model.loss_ = nets, x_f.shape[1], len(x_f), float("nan")
    return timing


# ---------------------------------------------------------------- the bare chain of the same shapes
def bare_fit(architecture: str, section: Mapping[str, Any], f: int, p: int, n: int, *, epochs: int,
             precision: str, seed: int = 0) -> tuple[float, float]:
    """Time ``epochs`` steps of the bare chain of the model's shapes (module docstring)."""
    once, twice = layer_sizes(architecture, section, f, p)
    with seeded(seed):
        nets = [[(torch.randn(b, a) / a ** 0.5, torch.zeros(b)) for a, b in pairwise(sizes)] for sizes in once + twice]
        leaves = [t.requires_grad_() for net in nets for layer in net for t in layer]
        x_f, x_p = torch.randn(n, f), torch.randn(n, p)
    optimizer = torch.optim.Adam(leaves, lr=1e-3, fused=True)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")

    def run(net: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
        for i, (w, b) in enumerate(net):
            x = torch.addmm(b, x, w.t())
            x = torch.relu(x) if i < len(net) - 1 else x
        return x

    def loop() -> None:
        for _ in range(epochs):
            with autocast:
                if architecture == "dmlp":
                    outs = [run(nets[0], x_f), run(nets[1], x_p)]
                else:
                    z_f, z_p = run(nets[0], x_f), run(nets[1], x_p)
                    outs = [run(nets[2], torch.cat([z_f, z_p])), run(nets[3], torch.cat([z_p, z_f]))]
                loss = sum(o.float().square().mean() for o in outs)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        float(loss.detach())
    return timed_fit(loop)


def main(
    epochs: int = typer.Option(1024, "--epochs", help="epochs per fit (paper: 1024); seconds are scaled to 1024"),
    models: Optional[List[str]] = typer.Option(None, "--models", help="models to time (default: every declared one)"),
    threads: int = typer.Option(1, "--threads", help="torch threads for this project's trainer"),
    reference_threads: int = typer.Option(2, "--reference-threads", help="torch threads for the plain loop"),
    no_reference: bool = typer.Option(False, "--no-reference", help="skip the plain loop"),
    precision: Optional[List[str]] = typer.Option(None, "--precision",
                                                  help="fp32 and/or bf16 (default both; bf16 is slow without "
                                                       "AMX / AVX512-BF16)"),
    repeats: int = typer.Option(3, "--repeats", help="time each run this many times, round robin; print the best"),
    random_draws: Optional[List[str]] = typer.Option(None, "--random-draws",
                                                      help="also time these train.random_draws (e.g. lanes16)"),
) -> None:
    params = io.load_params()
    names = list(models or declared(params))
    for name in names:
        spec(params, name)  # an undeclared name fails before anything runs
    impulse, phrases, table, source = load_data(params)
    n, f = impulse.shape
    scale = 1024 / epochs
    print(f"data: {source}, n = {n}; epochs per fit = {epochs} (seconds below scaled to 1024 epochs)")
    precisions = list(precision or ("fp32", "bf16"))
    default_masks = params["train"]["random_draws"]
    masks_runs = [default_masks, *(m for m in random_draws or () if m != default_masks)]
    bf16 = native_bf16()
    print(f"cpu: {torch.backends.cpu.get_cpu_capability()}, native bf16 matmuls: {bf16 or 'none (emulated: slow)'}")
    print(f"{'model':8} {'run':18} {'threads':>7} {'s/fit':>8} {'cpu s/fit':>9} {'ms/epoch':>9} {'GFLOP/s':>8} "
          f"{'of bare':>7}")
    for name in names:
        architecture = spec(params, name).architecture
        # a binary model's vector over the data's phrases; an SBERT model the table load_data gave (maybe synthetic)
        sbert = spec(params, name).encoding == "sbert"
        vectors = table if sbert else phrase_vectors(params, name, phrases, params["paths"]["phrase_embeddings"])
        set_threads(threads)
        # every timed fit follows a 2-epoch warm-up fit of the same shapes (allocator, oneDNN kernel selection)
        if architecture not in NEURAL:
            model = build(params, name, vectors)
            runs = [("ours", threads, timed_fit(lambda: model.fit(impulse, phrases)))]
        else:
            candidates: list[tuple[str, int, Callable[[int], tuple[float, float]]]] = []
            for precision in precisions:
                for masks in masks_runs:
                    def ours(e: int, precision: str = precision, masks: str = masks) -> tuple[float, float]:
                        model = build(params, name, vectors, epochs=e, precision=precision, random_draws=masks)
                        return timed_fit(lambda: model.fit(impulse, phrases))
                    candidates.append((f"ours {precision}" + ("" if masks == default_masks else f" {masks}"),
                                       threads, ours))
                shape = (architecture, params[name], f, vectors.dim, n)
                candidates.append((f"bare {precision}", threads,
                                   lambda e, precision=precision: bare_fit(*shape, epochs=e, precision=precision)))
            if not no_reference:
                def plain(e: int) -> tuple[float, float]:
                    set_threads(reference_threads)
                    try:
                        return plain_fit(build(params, name, vectors, epochs=e, precision="fp32"), impulse, phrases)
                    finally:
                        set_threads(threads)
                candidates.append(("plain", reference_threads, plain))
            for _, _, timed in candidates:
                timed(2)
            # round robin, best of --repeats: a slow spell of a shared machine hits every candidate alike
            best: dict[str, tuple[float, float]] = {}
            for _ in range(repeats):
                for label, _, timed in candidates:
                    result = timed(epochs)
                    best[label] = min(best.get(label, result), result)
            runs = [(label, n_threads, best[label]) for label, n_threads, _ in candidates]
        bare_seconds = {label.split()[1]: seconds for label, _, (seconds, _) in runs if label.startswith("bare")}
        for label, n_threads, (seconds, cpu) in runs:
            if architecture not in NEURAL:
                print(f"{name:8} {label:18} {n_threads:>7} {seconds:8.2f} {cpu:9.2f} {'-':>9} {'-':>8}")
                continue
            per_epoch = seconds / epochs
            gflops = flops_per_epoch(architecture, params[name], f, vectors.dim, n) / per_epoch / 1e9
            ratio = f"{bare_seconds[label.split()[1]] / seconds:7.2f}" if label.startswith("ours") else f"{'':7}"
            print(
                f"{name:8} {label:18} {n_threads:>7} {seconds * scale:8.1f} {cpu * scale:9.1f} "
                f"{per_epoch * 1e3:9.1f} {gflops:8.1f} {ratio}"
            )


if __name__ == "__main__":
    _cli.run(main, variadic=["--models", "--precision", "--random-draws"])

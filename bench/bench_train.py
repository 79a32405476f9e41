"""Benchmark: one fit of each translator at the paper's settings, this project's trainer beside a plain loop.

Run from the repo root::

    python -m bench.bench_train [--epochs 1024] [--models DAE_S DAE_B ...] [--threads 1] [--reference-threads 2]

Data: ``data/processed/profiles.npz`` + ``index.parquet`` (+ ``phrase_embeddings.npz``) when they exist, else a
synthetic set of the same shape (420 ramps along random MVV directions, random 384-d phrase vectors). For every
neural model it prints seconds per fit and achieved GFLOP/s of

- ``ours fp32`` / ``ours bf16``: ``forcelang.models`` (``train.precision`` fp32 / bf16) on ``--threads`` threads;
- ``plain``: a reference loop as one writes it first (``nn.Sequential`` + ``nn.Dropout`` + default
  ``torch.optim.Adam``, ``zero_grad()``, ``loss.item()`` every epoch) on ``--reference-threads`` threads.

FLOPs are counted from the layer sizes only: ``2 * in * out`` per sample per linear layer forward, times 3 for
forward + backward (nothing subtracted, e.g. for the first layer's unneeded input gradient); the DAE decoders run on
``2n`` rows (reconstruction + translation), the encoders on ``n``. GFLOP/s use wall time; ``cpu s/fit`` is the
process CPU time (all threads), steadier than wall time on a shared machine. Timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import time
from itertools import pairwise
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import nn

from forcelang import io, vocab
from forcelang.models import MODELS, make_model
from forcelang.models.losses import info_nce, mse, slot_cross_entropy
from forcelang.models.nets import BinaryCodec, SbertCodec
from forcelang.models.training import set_threads
from forcelang.phrases import BinaryVector, PhraseTable

PROCESSED = Path("data/processed")
NEURAL = ("DMLP_B", "DMLP_S", "DAE_B", "DAE_S")


def load_data() -> tuple[np.ndarray, list[vocab.Phrase], PhraseTable, str]:
    if (PROCESSED / "profiles.npz").is_file() and (PROCESSED / "phrase_embeddings.npz").is_file():
        impulse = io.load_npz(PROCESSED / "profiles.npz")["impulse"]
        index = pd.read_parquet(PROCESSED / "index.parquet", columns=["modifier", "direction"])
        table = PhraseTable.from_npz(PROCESSED / "phrase_embeddings.npz")
        return impulse, list(zip(index["modifier"], index["direction"])), table, "data/processed"
    rng = np.random.default_rng(0)
    phrases = [vocab.MVV_PHRASES[i] for i in rng.integers(0, len(vocab.MVV_PHRASES) - 1, 420)]
    t = np.linspace(4.0 / 256, 4.0, 256)
    ramps = rng.uniform(0.2, 2.0, (420, 1)) * np.clip(t / rng.uniform(0.5, 3.0, (420, 1)), 0, 1)
    impulse = np.stack([vocab.direction_vector(d)[:, None] * r[None] for (_, d), r in zip(phrases, ramps)])
    table = PhraseTable(phrases=vocab.MVV_PHRASES, vectors=rng.normal(size=(235, 384)), model="random-384")
    return impulse.reshape(420, 768).astype(np.float32), phrases, table, "synthetic (420 x 768)"


def layer_sizes(name: str, p: int) -> tuple[list[list[int]], list[list[int]]]:
    """(nets run on n rows, nets run on 2n rows)."""
    if name.startswith("DMLP"):
        return [[768, 512, 128, p], [p, 512, 128, 768]], []
    return [[768, 512, 128, 16], [p, 512, 128, 16]], [[16, 128, 512, 768], [16, 128, 512, p]]


def flops_per_epoch(name: str, p: int, n: int) -> float:
    once, twice = layer_sizes(name, p)
    macs = lambda nets: sum(a * b for sizes in nets for a, b in pairwise(sizes))  # noqa: E731
    return 3 * 2 * (n * macs(once) + 2 * n * macs(twice))


# ---------------------------------------------------------------- the plain reference loop
def sequential(sizes: list[int], dropout: float = 0.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
            if dropout:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


def plain_fit(
    name: str, impulse: np.ndarray, phrases: list[vocab.Phrase], table: PhraseTable, epochs: int
) -> tuple[float, float]:
    torch.manual_seed(0)
    codec = SbertCodec(table) if name.endswith("_S") else BinaryCodec(BinaryVector.for_data("data_words", phrases),
                                                                      "vector_mean")
    x_f, x_p, t_p = torch.from_numpy(impulse), codec.encode(phrases), codec.targets(phrases)
    p = codec.dim
    if name.startswith("DMLP"):
        f2p, p2f = sequential([768, 512, 128, p]), sequential([p, 512, 128, 768])
        model = nn.ModuleList([f2p, p2f])

        def loss_fn() -> torch.Tensor:
            noisy = x_f * torch.empty_like(x_f).uniform_(0.95, 1.05)
            return codec.error(f2p(noisy), t_p) + mse(p2f(x_p), x_f)
    else:
        e_f, e_p = sequential([768, 512, 128, 16], 0.1), sequential([p, 512, 128, 16], 0.1)
        d_f, d_p = sequential([16, 128, 512, 768]), sequential([16, 128, 512, p])
        model = nn.ModuleList([e_f, e_p, d_f, d_p])

        def loss_fn() -> torch.Tensor:
            z_f = e_f(x_f * torch.empty_like(x_f).uniform_(0.95, 1.05))
            z_p = e_p(x_p)
            rec = mse(d_f(z_f), x_f) + codec.error(d_p(z_p), t_p)
            trans = mse(d_f(z_p), x_f) + codec.error(d_p(z_f), t_p)
            return rec + info_nce(z_f, z_p, temperature=0.1) + trans
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(epochs):
        optimizer.zero_grad()
        loss = loss_fn()
        loss.backward()
        optimizer.step()
        loss.item()
    return time.perf_counter() - start, time.process_time() - cpu


def ours_fit(name: str, impulse, phrases, table, epochs: int, precision: str) -> tuple[float, float]:
    params = {"epochs": epochs} if name != "SVM_KNN" else {}
    model = make_model(name, params, phrase_table=table, precision=precision if name != "SVM_KNN" else None)
    start, cpu = time.perf_counter(), time.process_time()
    model.fit(impulse, phrases)
    return time.perf_counter() - start, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--epochs", type=int, default=1024, help="epochs per fit (paper: 1024); seconds are scaled to 1024")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--threads", type=int, default=1, help="torch threads for this project's trainer")
    parser.add_argument("--reference-threads", type=int, default=2, help="torch threads for the plain loop")
    parser.add_argument("--no-reference", action="store_true", help="skip the plain loop")
    args = parser.parse_args()

    impulse, phrases, table, source = load_data()
    n = len(impulse)
    scale = 1024 / args.epochs
    print(f"data: {source}, n = {n}; epochs per fit = {args.epochs} (seconds below scaled to 1024 epochs)")
    print(f"{'model':8} {'run':10} {'threads':>7} {'s/fit':>8} {'cpu s/fit':>9} {'ms/epoch':>9} {'GFLOP/s':>8}")
    for name in args.models:
        p = table.dim if name.endswith("_S") else BinaryVector.for_data("data_words", phrases).dim
        runs: list[tuple[str, int, tuple[float, float]]] = []
        set_threads(args.threads)
        # every timed fit follows a 2-epoch warm-up fit of the same shapes (allocator, oneDNN kernel selection)
        if name == "SVM_KNN":
            runs.append(("ours", args.threads, ours_fit(name, impulse, phrases, table, args.epochs, "fp32")))
        else:
            for precision in ("fp32", "bf16"):
                ours_fit(name, impulse, phrases, table, 2, precision)
                runs.append((f"ours {precision}", args.threads, ours_fit(name, impulse, phrases, table, args.epochs, precision)))
            if not args.no_reference:
                set_threads(args.reference_threads)
                plain_fit(name, impulse, phrases, table, 2)
                runs.append(("plain", args.reference_threads, plain_fit(name, impulse, phrases, table, args.epochs)))
        for label, threads, (seconds, cpu) in runs:
            if name == "SVM_KNN":
                print(f"{name:8} {label:10} {threads:>7} {seconds:8.2f} {cpu:9.2f} {'-':>9} {'-':>8}")
                continue
            per_epoch = seconds / args.epochs
            gflops = flops_per_epoch(name, p, n) / per_epoch / 1e9
            print(
                f"{name:8} {label:10} {threads:>7} {seconds * scale:8.1f} {cpu * scale:9.1f} "
                f"{per_epoch * 1e3:9.1f} {gflops:8.1f}"
            )


if __name__ == "__main__":
    main()

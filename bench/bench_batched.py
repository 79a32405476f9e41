"""Benchmark: a model's splits fitted one by one (the evaluation's default on a CPU) against one batched fit of S
splits (``train.batched``, ``forcelang/models/batched.py``; the default on a GPU).

Run from the repo root::

    python -m bench.bench_batched [--splits 4 16] [--epochs 32] [--models DMLP_B DAE_S ...] [--separate 2]
                                  [--repeats 2] [--threads 1] [--device auto] [--precision fp32]

The defaults take 5 minutes on 2 quiet cores of an AMD EPYC (2 x (2 + 4 + 16) fits of 32 epochs of each model).

Data: as ``bench_train`` (``paths.profiles`` + ``paths.index`` + ``paths.phrase_embeddings`` when they exist, else
420 synthetic trials x 768 with random 384-d phrase vectors). Splits: in-distribution-like, each a random 90 % of
the trials (378 training rows), seeded per split as the evaluation seeds them (``evaluate.split_seed``). Models:
the neural ones ``params.yaml`` declares, from their params sections (``--epochs`` overrides ``epochs``).

For every model it prints, in seconds per split scaled to 1024 epochs:

- ``separate``: ``--separate`` splits fitted one after the other, each by its own ``fit`` (one process, one device);
  the time per split does not depend on S, so it is measured once;
- ``batched S=..``: the S splits fitted together by ``batched.fit_together``, its time divided by S;
- ``ratio``: separate over batched (above 1: the batched fit is faster per split);
- ``max |d|``: the largest difference between a batched and a separate fit's phrase -> force predictions of the same
  split (the first ``--separate`` splits): the two agree to float rounding.

Every run follows a 2-epoch warm-up of the same shapes and is timed ``--repeats`` times, round robin over the runs
of a model; the best is printed (a slow spell of a shared machine then hits every run alike). On a CPU the separate
fits are what the evaluation runs, one per worker; a stage's pool of W one-thread workers divides both columns by
up to W. On a GPU every fit runs on the one device in the stage's process.
"""

from __future__ import annotations

import copy
import platform
import time
from pathlib import Path
from typing import Any, List, Mapping, Optional

import numpy as np
import torch
import typer

from forcelang import io
from forcelang.evaluate import split_seed
from forcelang.models import architecture, declared, make_model, phrase_vectors, spec
from forcelang.models.batched import can_fit_together, fit_together
from forcelang.models.training import resolve_device, set_threads

try:
    from bench import _cli
    from bench.bench_train import load_data
except ModuleNotFoundError:  # run as a file, python bench/bench_batched.py
    import _cli  # type: ignore[no-redef]
    from bench_train import load_data  # type: ignore[no-redef]

TRAIN_FRACTION = 0.9


def processor() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` says."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def machine(device: str, threads: int) -> str:
    cpu = f"cpu: {processor()} ({torch.backends.cpu.get_cpu_capability()}), {threads} torch thread(s)"
    gpu = f"; gpu: {torch.cuda.get_device_name()}" if device == "cuda" else "; gpu: none"
    return f"device: {device}; {cpu}{gpu}; torch {torch.__version__}"


def split_rows(n: int, count: int, seed: int = 0) -> list[np.ndarray]:
    """``count`` training sets, each a random ``TRAIN_FRACTION`` of ``n`` rows, one seed per split."""
    size = int(round(TRAIN_FRACTION * n))
    return [np.sort(np.random.default_rng(split_seed(seed, "bench_batched", i)).permutation(n)[:size])
            for i in range(count)]


def run_params(params: Mapping[str, Any], name: str, *, epochs: int, device: str, precision: str | None) -> dict:
    run = copy.deepcopy(dict(params))
    run[name]["epochs"] = epochs
    run["train"]["device"] = device
    if precision is not None:
        run["train"]["precision"] = precision
    return run


def main(
    splits: Optional[List[int]] = typer.Option(None, "--splits", help="S, splits per batched fit (default 4 16)"),
    epochs: int = typer.Option(32, "--epochs", help="epochs per fit; seconds are scaled to 1024"),
    models: Optional[List[str]] = typer.Option(None, "--models", help="models to time (default: the neural ones)"),
    separate: int = typer.Option(2, "--separate", help="splits fitted one by one for the separate column"),
    repeats: int = typer.Option(2, "--repeats", help="time each run this many times, round robin; print the best"),
    threads: int = typer.Option(1, "--threads", help="torch threads"),
    device: str = typer.Option("auto", "--device", help="train.device: auto, cpu or cuda"),
    precision: Optional[str] = typer.Option(None, "--precision", help="train.precision (default: params.yaml's)"),
) -> None:
    params = io.load_params()
    sizes = sorted(set(splits or (4, 16)))
    neural = [n for n in declared(params) if can_fit_together(architecture(spec(params, n).architecture))]
    names = list(models or neural)
    for name in names:
        spec(params, name)  # an undeclared name fails before anything runs
        if name not in neural:
            raise typer.BadParameter(f"{name} trains no torch nets", param_hint="--models")
    set_threads(threads)
    resolved = resolve_device(device)
    impulse, phrases, table, source = load_data(params)
    rows = split_rows(len(impulse), max(max(sizes), separate))
    pairs = [(impulse[r], [phrases[i] for i in r]) for r in rows]
    scale = 1024 / epochs
    print(f"data: {source}, {len(rows[0])} training rows per split; epochs per fit = {epochs} "
          f"(seconds below scaled to 1024 epochs)")
    print(machine(resolved, threads))
    print(f"{'model':8} {'run':14} {'s/split':>8} {'ratio':>6} {'max |d|':>8}")
    for name in names:
        sbert = spec(params, name).encoding == "sbert"
        vectors = table if sbert else phrase_vectors(params, name, phrases, params["paths"]["phrase_embeddings"])

        def models_for(count: int, e: int) -> list:
            run = run_params(params, name, epochs=e, device=device, precision=precision)
            return [make_model(run, name, phrase_vectors=vectors, seed=split_seed(0, "bench_batched", i))
                    for i in range(count)]

        def one_by_one(e: int) -> tuple[float, list]:
            fitted = models_for(separate, e)
            start = time.perf_counter()
            for model, pair in zip(fitted, pairs):
                model.fit(*pair)
            return (time.perf_counter() - start) / separate, fitted

        def together(count: int, e: int) -> tuple[float, list]:
            fitted = models_for(count, e)
            start = time.perf_counter()
            fit_together(fitted, pairs[:count])
            return (time.perf_counter() - start) / count, fitted

        runs = {"separate": one_by_one, **{f"batched S={s}": (lambda e, s=s: together(s, e)) for s in sizes}}
        for timed in runs.values():
            timed(2)  # warm-up: allocator, kernel selection
        best: dict[str, float] = {}
        last: dict[str, list] = {}
        for _ in range(repeats):
            for label, timed in runs.items():
                seconds, last[label] = timed(epochs)
                best[label] = min(best.get(label, seconds), seconds)
        reference = [m.phrase_to_force(phrases) for m in last["separate"]]
        for label in runs:
            shared = min(separate, len(last[label]))
            diff = max(float(np.abs(m.phrase_to_force(phrases) - ref).max())
                       for m, ref in zip(last[label][:shared], reference[:shared]))
            ratio = best["separate"] / best[label]
            print(f"{name:8} {label:14} {best[label] * scale:8.2f} {ratio:6.2f} {diff:8.1e}")


if __name__ == "__main__":
    _cli.run(main, variadic=["--models", "--splits"])

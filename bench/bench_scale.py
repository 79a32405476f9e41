"""Benchmark: the cost of one evaluation split as the study grows (10, 20, 40 simulated participants).

For each participant count it writes a simulated study (``forcelang.simulate``, seed 0: the first 10 participants
are the shipped ones), runs the pipeline's own stages ``ingest -> normalize -> resample -> embed -> embed_words``
on it in a scratch folder (``params.yaml`` as shipped, tracking off), draws ``--seeds`` in_distribution splits and
evaluates every declared model on them with ``forcelang.evaluate.evaluate_setting``, as the evaluate stages do.
Printed per participant count: trials, training rows per split, the seconds of one split's fits (all models, one
thread each, at the paper's 1024 epochs), each model's share, and the wall seconds of the evaluation at
``eval.workers`` per split. Each neural model is evaluated at ``--epochs`` and twice that: the difference is the
cost of the epochs, the rest a fixed cost per fit, and the two give the figure at 1024 epochs (a 2-epoch run before
them warms the workers, whose first fit also pays for imports and kernel selection); then the exponent ``b`` of
``seconds ~ trials^b`` fitted by least squares on the log-log points (full-batch training is linear in the rows,
so b ~ 1 while the fits dominate).

    python -m bench.bench_scale [--participants 10 20 40] [--seeds 2] [--epochs 64] [--models DAE_S ...]
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Optional

import numpy as np
import pandas as pd
import typer
import yaml

from forcelang import io
from forcelang.evaluate import Inputs, evaluate_setting
from forcelang.models import declared, spec
from forcelang.pool import resolve_workers
from forcelang.simulate import simulate_study
from forcelang.splits import make_splits

try:
    from bench import _cli
except ModuleNotFoundError:  # run as a file, python bench/bench_scale.py
    import _cli  # type: ignore[no-redef]

REPO = Path(__file__).resolve().parents[1]
FULL_EPOCHS = 1024
PREPARE = ("ingest", "normalize", "resample", "embed", "embed_words")


def prepare(folder: Path, params: dict, participants: int) -> dict:
    """A scratch project in ``folder`` holding ``participants`` simulated participants, run up to the embeddings
    by the pipeline's own stage scripts; returns its params (paths relative to ``folder``)."""
    simulate_study(folder / "raw", participants=participants, seed=0)
    run = copy.deepcopy(params)
    run["data"]["raw_dir"] = "raw"
    run["tracking"]["enabled"] = False
    (folder / "params.yaml").write_text(yaml.safe_dump(run, sort_keys=False), encoding="utf-8")
    if (REPO / ".sbert").exists():
        (folder / ".sbert").symlink_to(REPO / ".sbert")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    for stage in PREPARE:
        subprocess.run([sys.executable, "-m", f"stages.{stage}"], cwd=folder, env=env, check=True,
                       stdout=subprocess.DEVNULL)
    return run


def at_full_epochs(timings: dict, epochs: int) -> tuple[float, float]:
    """(fit seconds, wall seconds) at 1024 epochs from runs at ``epochs`` and ``2 * epochs``: the difference is the
    cost of ``epochs`` epochs, the rest a fixed cost per fit (model build, a fresh worker's first kernels)."""
    (fit1, wall1), (fit2, wall2) = timings[epochs], timings[2 * epochs]
    per_epoch_fit, per_epoch_wall = (fit2 - fit1) / epochs, (wall2 - wall1) / epochs
    return (fit1 + per_epoch_fit * (FULL_EPOCHS - epochs), wall1 + per_epoch_wall * (FULL_EPOCHS - epochs))


def fit_exponent(trials: list[int], seconds: list[float]) -> float:
    """``b`` of ``seconds = a * trials^b``, least squares on the logs."""
    return float(np.polyfit(np.log(trials), np.log(seconds), 1)[0])


def main(
    participants: Optional[List[int]] = typer.Option(None, "--participants", help="study sizes (default 10 20 40)"),
    seeds: int = typer.Option(2, "--seeds", help="in_distribution splits per study size"),
    epochs: int = typer.Option(64, "--epochs", help="epochs of the shorter neural fit (the longer: twice that); "
                               "seconds are extrapolated to 1024"),
    models: Optional[List[str]] = typer.Option(None, "--models", help="models to time (default: every declared one)"),
) -> None:
    params = io.load_params()
    names = list(models or declared(params))
    for name in names:
        spec(params, name)
    sizes = list(participants or (10, 20, 40))
    workers = resolve_workers(params["eval"]["workers"], seeds)
    print(f"in_distribution, {seeds} splits per size, {len(names)} models, {epochs} and {2 * epochs} epochs "
          f"(extrapolated to {FULL_EPOCHS}), workers={workers}")
    print(f"{'participants':>12} {'trials':>7} {'train':>6} {'fit s/split':>11} {'wall s/split':>12}  "
          "per model (s/fit)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            folder = Path(tmp) / f"p{size}"
            folder.mkdir()
            run = prepare(folder, params, size)
            paths = {k: folder / v for k, v in run["paths"].items()}
            inputs = Inputs(profiles=paths["profiles"], index=paths["index"], words=paths["word_embeddings"],
                            phrase_table=paths["phrase_embeddings"])
            index = pd.read_parquet(inputs.index)
            ev = run["eval"]
            splits = make_splits(index, "in_distribution", seed=ev["seed"],
                                 options={**ev["in_distribution"], "seeds": seeds})
            per_model, wall = {}, 0.0
            for name in names:
                neural = "epochs" in run[name]
                timings = {}  # epochs -> (mean fit seconds, wall seconds)
                # a 2-epoch run first warms the workers (imports, first kernels), so both timed runs are warm
                for e in (2, epochs, 2 * epochs) if neural else (None,):
                    if neural:
                        run[name]["epochs"] = e
                    out = folder / "eval" / f"{name}-{e}"
                    start = time.perf_counter()
                    evaluate_setting("in_distribution", name, splits=splits, params=run, inputs=inputs,
                                     out_dir=out, workers=workers, progress=False)
                    fits = [io.read_json(p)["fit_seconds"] for p in (out / "checkpoints").glob("*.json")]
                    timings[e] = (float(np.mean(fits)), time.perf_counter() - start)
                per_model[name], stage_wall = (at_full_epochs(timings, epochs) if neural else timings[None])
                wall += stage_wall
            split_seconds = sum(per_model.values())
            rows.append((size, len(index), split_seconds))
            print(f"{size:>12} {len(index):>7} {len(splits[0]['train']):>6} {split_seconds:>11.1f} "
                  f"{wall / seeds:>12.1f}  " + ", ".join(f"{m} {s:.1f}" for m, s in per_model.items()))
    if len(rows) > 1:
        b = fit_exponent([r[1] for r in rows], [r[2] for r in rows])
        print(f"fitted exponent: fit seconds per split ~ trials^{b:.2f}")


if __name__ == "__main__":
    _cli.run(main, variadic=["--participants", "--models"])

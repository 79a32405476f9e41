"""Benchmark: the in_distribution grid as the pipeline runs it vs a plain sequential loop, on the same data.

(a) ``forcelang.evaluate.evaluate_setting`` for every model ``params.yaml`` declares (``models``; worker pool of ``eval.workers``, one
    torch thread per worker, metric words looked up in ``word_embeddings.npz``), exactly as the evaluate stages;
(b) a plain loop in this process, written the way the authors' code trains and scores: each split, each model in
    turn with 2 torch threads, the neural nets trained by ``bench_train.plain_fit`` (the same ``nn.Sequential`` nets,
    torch's default Adam, each DAE decoder called once per input, the loss read back every epoch), ModSim/DirSim by
    encoding the predicted and true words with SBERT once per test trial.

Both use the same splits, params (epochs overridden by ``--epochs``) and seeds. Prints the wall seconds of each, their
ratio, and the full protocol's extrapolated time from (a)'s per-split fit times (neural fits scaled by
1024 / epochs, splits = 30 seeds + held-out modifiers + directions present [+ participants with --loso]).

    python bench/bench_grid.py --seeds 2 --epochs 64

Needs the files ``paths.profiles``, ``paths.index``, ``paths.word_embeddings`` and ``paths.phrase_embeddings``
(``dvc repro embed embed_words``), or files of those names in the folder ``--data``.
"""

from __future__ import annotations

import copy
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd
import typer

from forcelang import io, metrics, sbert, vocab
from forcelang.evaluate import Inputs, evaluate_setting, split_seed
from forcelang.models import declared, make_model, phrase_vectors, spec
from forcelang.models.training import set_threads
from forcelang.pool import resolve_workers
from forcelang.splits import make_splits

try:
    from bench.bench_train import NEURAL, plain_fit
except ModuleNotFoundError:  # run as a file, python bench/bench_grid.py
    from bench_train import NEURAL, plain_fit  # type: ignore[no-redef]

FULL_EPOCHS = 1024
FULL_SEEDS = 30


def project_way(
    splits: list[dict], params: dict, inputs: Inputs, models: list[str], out: Path
) -> tuple[float, dict[str, float]]:
    """Wall seconds and each model's mean PhraseSim."""
    start = time.perf_counter()
    phrasesim = {}
    for model in models:
        summary = evaluate_setting("in_distribution", model, splits=splits, params=params, inputs=inputs,
                                   out_dir=out / model, workers=params["eval"].get("workers", "auto"))
        means = summary.split_means
        phrasesim[model] = float(means.loc[means.metric == "PhraseSim", "value"].mean())
    return time.perf_counter() - start, phrasesim


def plain_way(splits: list[dict], params: dict, inputs: Inputs, models: list[str]) -> tuple[float, dict[str, float]]:
    """Wall seconds and each model's mean PhraseSim (over all test trials of all splits)."""
    start = time.perf_counter()
    set_threads(2)
    impulse = io.load_npz(inputs.profiles)["impulse"]
    index = pd.read_parquet(inputs.index)
    scale = index["scale"].to_numpy()[:, None]
    phrases = list(zip(index["modifier"], index["direction"]))
    vectors = {name: phrase_vectors(params, name, phrases, inputs.phrase_table) for name in models}
    encoder = sbert.load_encoder(params["metrics"]["sbert_model"])
    sims: dict[str, list[float]] = {name: [] for name in models}
    for i, split in enumerate(splits):
        train, test = np.asarray(split["train"]), np.asarray(split["test"])
        for name in models:
            model = make_model(params, name, phrase_vectors=vectors[name],
                               seed=split_seed(params[name].get("seed", 0), "in_distribution", i))
            if spec(params, name).architecture in NEURAL:  # nn.Sequential, default Adam, the decoders run twice
                plain_fit(model, impulse[train], [phrases[r] for r in train])
            else:
                model.fit(impulse[train], [phrases[r] for r in train])
            pred = model.phrase_to_force([phrases[r] for r in test]) * scale[test]
            metrics.fpacc(pred, impulse[test] * scale[test])
            metrics.fdacc(pred, impulse[test] * scale[test])
            for (pm, pd_), r in zip(model.force_to_phrase(impulse[test]), test):
                tm, td = phrases[r]
                v = sbert.encode(encoder, [pm, tm, vocab.direction_text(pd_), vocab.direction_text(td)])
                v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
                mod = 1.0 if pm == tm else float(v[0] @ v[1])
                sims[name].append((mod + (1.0 if pd_ == td else float(v[2] @ v[3]))) / 2)
    return time.perf_counter() - start, {name: float(np.mean(v)) for name, v in sims.items()}


def full_protocol_seconds(out: Path, models: list[str], params: dict, epochs: int, n_splits: int) -> float:
    """Extrapolated wall time of every model on ``n_splits`` full-epoch splits, spread over the workers."""
    total = 0.0
    for model in models:
        fits = [io.read_json(p)["fit_seconds"] for p in (out / model / "checkpoints").glob("*.json")]
        factor = FULL_EPOCHS / epochs if "epochs" in params[model] else 1.0
        total += float(np.mean(fits)) * factor * n_splits
    return total / resolve_workers(params["eval"].get("workers", "auto"), n_splits)


def main(
    seeds: int = typer.Option(2, "--seeds", help="in_distribution splits to run"),
    epochs: int = typer.Option(FULL_EPOCHS, "--epochs", help="epochs per neural fit"),
    data: Optional[Path] = typer.Option(None, "--data", help="folder holding the four input files under their "
                                        "params.yaml names (default: the paths params.yaml gives)"),
    loso: bool = typer.Option(False, "--loso", help="count loso splits in the full-protocol estimate"),
) -> None:
    params = copy.deepcopy(io.load_params())
    models = list(declared(params))
    for model in models:
        if "epochs" in params[model]:
            params[model]["epochs"] = epochs
    paths = {key: Path(params["paths"][key]) for key in ("profiles", "index", "word_embeddings", "phrase_embeddings")}
    if data is not None:
        paths = {key: data / path.name for key, path in paths.items()}
    inputs = Inputs(profiles=paths["profiles"], index=paths["index"], words=paths["word_embeddings"],
                    phrase_table=paths["phrase_embeddings"])
    missing = [str(p) for p in paths.values() if not p.exists()]
    if missing:
        raise SystemExit(f"missing {missing}: run `dvc repro embed embed_words` first")
    index = pd.read_parquet(inputs.index)
    ev = params["eval"]
    splits = make_splits(index, "in_distribution", seed=ev["seed"], options={**ev["in_distribution"], "seeds": seeds})
    with tempfile.TemporaryDirectory() as tmp:
        a, sim_a = project_way(splits, params, inputs, models, Path(tmp))
        n_full = (FULL_SEEDS + len(set(index["modifier"]) - {""}) + len(set(index["direction"]) - {""})
                  + (index["participant"].nunique() if loso else 0))
        full = full_protocol_seconds(Path(tmp), models, params, epochs, n_full)
    b, sim_b = plain_way(splits, params, inputs, models)
    print(f"{len(index)} trials, {seeds} in_distribution splits x {len(models)} models, {epochs} epochs, "
          f"workers={resolve_workers(ev.get('workers', 'auto'), seeds)}")
    print(f"(a) project (evaluate_setting, worker pool): {a:8.1f} s")
    print(f"(b) plain sequential loop, 2 threads:       {b:8.1f} s")
    print(f"ratio (b) / (a): {b / a:.2f}x")
    print("mean PhraseSim (a) / (b): " + ", ".join(f"{m} {sim_a[m]:.3f}/{sim_b[m]:.3f}" for m in models))
    print(f"extrapolated full protocol ({n_full} splits x {len(models)} models, {FULL_EPOCHS} epochs): "
          f"{full / 60:.1f} min of evaluation (upper bound: fixed per-fit costs are scaled with the epochs too)")


if __name__ == "__main__":
    typer.run(main)

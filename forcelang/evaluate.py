"""Fit and score one model on every split of one setting, and write the stage's outputs.

Where it sits: ``python -m stages.evaluate SETTING MODEL`` (the ``evaluate_{b,s}@(setting, model)`` stages) calls
:func:`evaluate_setting` with the splits of ``<paths.splits>/<setting>.json``. Each split is a :class:`SplitTask`.
A worker (:mod:`forcelang.pool`: a process forked from the stage's here, or a Dask worker, ``eval.backend``) trains ``MODEL`` on the
train rows (scaled units, seed from :func:`split_seed`), predicts the test rows both ways, maps the predicted
impulses back to newton-seconds with each test trial's own participant ``scale``, scores them with
:func:`forcelang.metrics.score` and returns it all. The stage's process files each split in the checkpoint store
(:mod:`forcelang.checkpoints`) as its result arrives, reuses the splits the store already holds under the same key,
then writes the outputs in ``<paths.eval>/<setting>/<MODEL>/``:

- ``splits.parquet``: setting, split, held_out, model, metric, value — the mean of each metric over a split's test
  trials (5 rows per split);
- ``trials.parquet``: one row per (split, test trial): split, held_out, row, participant, trial, modifier,
  direction (true), pred_modifier, pred_direction, FPAcc, FDAcc, ModSim, DirSim, PhraseSim;
- ``predictions.npz``: ``split`` (m,) str, ``row`` (m,) int64, ``impulse`` float32 (m, 3 * steps) predicted
  phrase->force impulse in N·s, in the order of ``trials.parquet``;
- ``fits.json``: the precisions and devices the fits ran in (``train.precision`` / ``train.device`` as resolved on
  the machine that fitted them), which the report names.

Results never depend on the number of workers: every split runs with the same torch thread count
(``train.threads``) and its own seed.

With the batched path on (``train.batched``, :func:`~forcelang.checkpoints.batched_fits`: by default on a CUDA
device), the stage fits a neural model's missing splits together in its own process as one stacked model
(``forcelang.models.batched``: each split ends as its own fit would, to float rounding), then scores and files each
split as a worker does (:func:`fit_and_score_together`).
"""

from __future__ import annotations

import functools
import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from forcelang import io, metrics
from forcelang.checkpoints import CheckpointStore, batched_fits, check_code, code_hash, split_key, stem
from forcelang.models import batched, make_model, spec, train_settings
from forcelang.models.base import Translator
from forcelang.models.training import resolve_device, resolve_precision, set_threads
from forcelang.phrases import BinaryVector, PhraseTable
from forcelang.pool import Pool
from forcelang.progress import bar
from forcelang.protocol import ProtocolProgress

FITS_FILE = "fits.json"


@dataclass(frozen=True)
class Inputs:
    """The files an evaluation reads (``phrase_table`` only for the SBERT models)."""

    profiles: Path
    index: Path
    words: Path
    phrase_table: Path | None = None

    def hashes(self) -> dict[str, str]:
        """sha256 of each input file's content, by role."""
        files = {"profiles": self.profiles, "index": self.index, "words": self.words}
        if self.phrase_table is not None:
            files["phrase_table"] = self.phrase_table
        return {role: io.file_sha256(path) for role, path in files.items()}


@dataclass(frozen=True)
class SplitTask:
    """One split's fit, as sent to a worker: everything it needs and nothing it could read differently there."""

    split: Mapping[str, Any]  # name, held_out, train and test rows
    model: str
    params: Mapping[str, Any]  # train.device and train.precision resolved where the stage runs
    seed: int
    key: str  # the checkpoint key (forcelang.checkpoints.split_key)
    binary: Mapping[str, Any] | None  # the binary vector's config; None for an SBERT model
    inputs: Inputs
    hashes: Mapping[str, str]  # the inputs' sha256, which key the worker's cache of the loaded inputs
    code: str  # the stage's forcelang code hash, checked in the worker

    @property
    def name(self) -> str:
        return str(self.split["name"])


def split_seed(base_seed: int, setting: str, split_index: int) -> int:
    """Deterministic per-split training seed from the model's ``seed`` param, the setting and the split index."""
    digest = hashlib.sha256(f"{int(base_seed)}|{setting}|{int(split_index)}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


@dataclass
class EvalSummary:
    """What :func:`evaluate_setting` did: split names fitted now and reused from checkpoints."""

    fitted: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    split_means: pd.DataFrame | None = None
    precision: str = "none"  # what the fits ran in (train.precision resolved here); none: a model with no torch
    device: str = "none"  # where they ran (train.device resolved here); none: a model with no torch


@functools.lru_cache(maxsize=2)
def _load_data(inputs: Inputs, _hashes: tuple) -> dict[str, Any]:
    """Loaded once per worker process (keyed by the input hashes, so a changed file is reread)."""
    profiles = io.load_npz(inputs.profiles)
    index = pd.read_parquet(inputs.index)
    if len(index) != len(profiles["impulse"]):
        raise ValueError(f"{inputs.index}: {len(index)} rows but {inputs.profiles} holds "
                         f"{len(profiles['impulse'])} profiles")
    return {
        "impulse": np.asarray(profiles["impulse"], dtype=np.float32),
        "index": index,
        "position": pd.Index(index["row"].to_numpy()),
        "words": metrics.WordTable.from_npz(inputs.words),
        "phrase_table": PhraseTable.from_npz(inputs.phrase_table) if inputs.phrase_table is not None else None,
        "phrases": list(zip(index["modifier"].astype(str), index["direction"].astype(str))),
    }


def _positions(data: dict[str, Any], rows: Sequence[int], name: str) -> np.ndarray:
    pos = data["position"].get_indexer(np.asarray(rows))
    if (pos < 0).any():
        raise ValueError(f"split {name!r}: rows {np.asarray(rows)[pos < 0][:5].tolist()} are not in index.parquet")
    return pos


def _task_data(task: SplitTask, data: dict[str, Any] | None = None) -> dict[str, Any]:
    """``data`` when given (a Dask worker is sent the loaded inputs), else the task's inputs read once per process."""
    return data if data is not None else _load_data(task.inputs, tuple(sorted(task.hashes.items())))


def task_model(task: SplitTask, data: dict[str, Any] | None = None) -> Translator:
    """The unfitted model of a task's split: its seed, its phrase vectors."""
    data = _task_data(task, data)
    vectors = BinaryVector.from_config(task.binary) if task.binary is not None else data["phrase_table"]
    return make_model(task.params, task.model, phrase_vectors=vectors, seed=task.seed)


def training_pairs(task: SplitTask, data: dict[str, Any] | None = None) -> tuple[np.ndarray, list[tuple[str, str]]]:
    """The impulses and phrases of a task's train rows."""
    data = _task_data(task, data)
    train = _positions(data, task.split["train"], task.name)
    return data["impulse"][train], [data["phrases"][i] for i in train]


def fit_and_score(task: SplitTask, data: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train on one split's train rows and score its test rows; runs inside a worker and writes nothing. Returns the
    split's checkpoint, ``arrays`` (the npz's) and ``record`` (the json's but the npz's sha256), for the stage's
    process to file (:meth:`CheckpointStore.save`). ``data``: the loaded inputs (a Dask worker is sent them), else
    read from ``task.inputs`` once per process."""
    check_code(task.code)
    set_threads(int(task.params["train"]["threads"]))
    data = _task_data(task, data)  # read before the clock starts
    start = time.perf_counter()
    model = task_model(task, data)
    model.fit(*training_pairs(task, data))
    return score_split(task, model, fit_seconds=time.perf_counter() - start, data=data)


def fit_and_score_together(tasks: Sequence[SplitTask], *, desc: str, progress: bool) -> list[dict[str, Any]]:
    """The batched path (:func:`batched_fits`): fit the splits of ``tasks`` (one setting and model) together in this
    process as one stacked model (``forcelang.models.batched``; a GPU is not shared across worker processes), then
    score each split as :func:`fit_and_score` does, returning the same results. Each record's ``fit_seconds`` is the
    batched fit's time divided by the number of splits."""
    set_threads(int(tasks[0].params["train"]["threads"]))
    _task_data(tasks[0])
    start = time.perf_counter()
    models = [task_model(task) for task in tasks]
    batched.fit_together(models, [training_pairs(task) for task in tasks], progress=progress, desc=desc)
    seconds = (time.perf_counter() - start) / len(tasks)
    return [score_split(task, model, fit_seconds=seconds) for task, model in zip(tasks, models)]


def score_split(task: SplitTask, model: Translator, *, fit_seconds: float,
                data: dict[str, Any] | None = None) -> dict[str, Any]:
    """Score a task's fitted model on its split's test rows: the checkpoint's ``arrays`` and ``record``."""
    data, split = _task_data(task, data), task.split
    train = _positions(data, split["train"], task.name)
    test = _positions(data, split["test"], task.name)
    index, phrases = data["index"], data["phrases"]
    true_phrases = [phrases[i] for i in test]
    scale = index["scale"].to_numpy(dtype=np.float64)[test][:, None]
    pred_impulse = np.asarray(model.phrase_to_force(true_phrases), dtype=np.float64) * scale
    pred_phrases = [tuple(p) for p in model.force_to_phrase(data["impulse"][test])]
    true_impulse = data["impulse"][test].astype(np.float64) * scale
    scores = metrics.score(pred_impulse=pred_impulse, true_impulse=true_impulse, pred_phrases=pred_phrases,
                           true_phrases=true_phrases, table=data["words"])
    arrays = {
        "row": np.asarray(split["test"], dtype=np.int64),
        "impulse": pred_impulse.astype(np.float32),
        "pred_modifier": np.array([m for m, _ in pred_phrases], dtype=str),
        "pred_direction": np.array([d for _, d in pred_phrases], dtype=str),
        **{m: scores[m].to_numpy() for m in metrics.METRICS},
    }
    record = {
        "key": task.key, "name": task.name, "held_out": split["held_out"], "model": task.model,
        "seed": task.seed, "n_train": len(train), "n_test": len(test), "fit_seconds": round(fit_seconds, 3),
        "precision": model.params.get("precision") if hasattr(model, "params") else None,  # as resolved here
        "device": getattr(model, "device_", None),  # where a neural model's fit ran
    }
    return {"arrays": arrays, "record": record}


def _run_tasks(tasks: list[SplitTask], *, pool: Pool, data: dict[str, Any] | None, store: CheckpointStore,
               desc: str, progress: bool, protocol: ProtocolProgress | None = None) -> None:
    """Fit every task on ``pool``, filing each split in ``store`` as its result arrives (a killed stage keeps every
    split that finished); ``data``: the loaded inputs to send to the workers, or None (they read the files)."""
    if not tasks:
        return
    seconds: list[float] = []
    with pool.start(len(tasks)) as workers, \
            bar(total=len(tasks), desc=desc, unit="split", disable=None if progress else True) as pbar:
        for result in workers.imap_unordered(fit_and_score, tasks, data):
            store.save(result["arrays"], result["record"])
            seconds.append(float(result["record"]["fit_seconds"]))
            if protocol is not None:
                pbar.set_postfix_str(protocol.postfix(len(seconds), len(tasks) - len(seconds),
                                                      float(np.mean(seconds)), workers.slots), refresh=False)
            pbar.update(1)


def evaluate_setting(
    setting: str,
    model: str,
    *,
    splits: Sequence[Mapping[str, Any]],
    params: Mapping[str, Any],
    inputs: Inputs,
    out_dir: str | os.PathLike,
    checkpoints: str | os.PathLike | None = None,
    workers: int | str = "auto",
    progress: bool = True,
    protocol: ProtocolProgress | None = None,
) -> EvalSummary:
    """Evaluate ``model`` (params section ``params[model]``) on ``splits`` of ``setting``; write ``out_dir``.
    ``checkpoints``: the folder of the split checkpoints (:class:`CheckpointStore`); the stages pass
    ``<paths.checkpoints>/<setting>/<MODEL>``, outside their DVC output; default ``<out_dir>/checkpoints``.
    ``workers`` is ``eval.workers``; the splits run where ``eval.backend`` says (:class:`forcelang.pool.Pool`).
    ``protocol`` (the evaluate stages: :meth:`ProtocolProgress.scan`) adds the whole protocol's splits done and time
    left to the progress bar."""
    pool = Pool.from_params(params, workers=workers)  # a mistyped eval.backend fails before any work
    sbert = spec(params, model).encoding == "sbert"
    if not splits:
        raise ValueError(f"splits: setting {setting!r} has no splits")
    if sbert and inputs.phrase_table is None:
        raise ValueError(f"{model} needs the SBERT phrase table (paths.phrase_embeddings)")
    if not sbert:
        inputs = Inputs(profiles=inputs.profiles, index=inputs.index, words=inputs.words)
    out = Path(out_dir)
    store = CheckpointStore(checkpoints if checkpoints is not None else out / "checkpoints")
    binary = None
    if not sbert:
        # Over every trial of the data set (the authors' code builds its word list before splitting).
        index = pd.read_parquet(inputs.index, columns=["modifier", "direction"])
        phrases = list(zip(index["modifier"].astype(str), index["direction"].astype(str)))
        binary = BinaryVector.from_params(params, phrases).config
    hashes = inputs.hashes()
    code = code_hash()
    names = [str(s["name"]) for s in splits]
    if len({stem(n) for n in names}) != len(names):
        raise ValueError(f"splits: setting {setting!r} has duplicate split names")

    train = train_settings(params, model)
    summary = EvalSummary(
        precision=resolve_precision(train["precision"], train.get("device", "cpu")) if "precision" in train else "none",
        device=resolve_device(train["device"]) if "device" in train else "none")
    # `auto` resolved here, as the key has it: a worker on another machine would resolve it otherwise
    device = resolve_device(params["train"]["device"])
    task_params = {**params, "train": {**params["train"], "device": device,
                                       "precision": resolve_precision(params["train"]["precision"], device)}}
    tasks = []
    for i, split in enumerate(splits):
        seed = split_seed(params[model].get("seed", 0), setting, i)  # SVM_KNN has no seed: it draws nothing
        key = split_key(split=split, model=model, params=params, hashes=hashes, seed=seed, binary=binary, code=code)
        if store.reusable(split["name"], key, split["test"]):
            summary.reused.append(split["name"])
            continue
        summary.fitted.append(split["name"])
        tasks.append(SplitTask(split=dict(split), model=model, params=task_params, seed=seed, key=key,
                               binary=binary, inputs=inputs, hashes=hashes, code=code))
    store.keep_only(names)
    if protocol is not None:
        protocol.done += len(summary.reused)
    if tasks and batched_fits(params, model):
        for result in fit_and_score_together(tasks, desc=f"{setting}/{model} x{len(tasks)}", progress=progress):
            store.save(result["arrays"], result["record"])
    else:
        # The inputs, loaded here once: Dask workers are sent them (they may be on machines without the files),
        # forked workers inherit them in this process's cache of _load_data; loky's read them from disk.
        data = _load_data(inputs, tuple(sorted(hashes.items()))) if tasks and pool.backend != "loky" else None
        _run_tasks(tasks, pool=pool, data=data if pool.backend == "dask" else None, store=store, desc=f"{setting}/{model}", progress=progress,
                   protocol=protocol)
    summary.split_means = write_outputs(setting, model, splits=splits, index_path=inputs.index, out_dir=out,
                                        store=store)
    return summary


def write_outputs(setting: str, model: str, *, splits: Sequence[Mapping[str, Any]], index_path: Path, out_dir: Path,
                  store: CheckpointStore) -> pd.DataFrame:
    """Assemble ``trials.parquet``, ``splits.parquet``, ``predictions.npz`` and ``fits.json`` from the checked
    checkpoints of ``store``."""
    index = pd.read_parquet(index_path).set_index("row")
    trials, impulses, records = [], [], []
    for split in splits:
        arrays = store.load(split["name"], split["test"])
        records.append(store.record(split["name"]))
        rows = arrays["row"]
        info = index.loc[rows]
        trials.append(pd.DataFrame({
            "split": split["name"], "held_out": split["held_out"], "row": rows,
            "participant": info["participant"].astype(str).to_numpy(), "trial": info["trial"].to_numpy(),
            "modifier": info["modifier"].astype(str).to_numpy(), "direction": info["direction"].astype(str).to_numpy(),
            "pred_modifier": arrays["pred_modifier"], "pred_direction": arrays["pred_direction"],
            **{m: arrays[m] for m in metrics.METRICS},
        }))
        impulses.append(arrays["impulse"])
    table = pd.concat(trials, ignore_index=True)
    means = (
        table.groupby("split", sort=False)[list(metrics.METRICS)].mean()
        .reset_index().melt(id_vars="split", var_name="metric", value_name="value")
    )
    held = {s["name"]: s["held_out"] for s in splits}
    means.insert(0, "setting", setting)
    means.insert(2, "held_out", means["split"].map(held))
    means.insert(3, "model", model)
    order = {s["name"]: i for i, s in enumerate(splits)}
    means = means.sort_values(["split", "metric"], key=lambda c: c.map(order) if c.name == "split"
                              else c.map({m: i for i, m in enumerate(metrics.METRICS)})).reset_index(drop=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    io.write_parquet(out_dir / "trials.parquet", table)
    io.write_parquet(out_dir / "splits.parquet", means)
    io.save_npz(out_dir / "predictions.npz", split=table["split"].to_numpy(dtype=str),
                row=table["row"].to_numpy(dtype=np.int64), impulse=np.concatenate(impulses).astype(np.float32))
    io.write_json(out_dir / FITS_FILE, {field: sorted({str(r[field]) for r in records if r.get(field)})
                                         for field in ("precision", "device")})
    return means


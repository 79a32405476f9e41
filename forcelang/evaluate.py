"""Fit and score one model on every split of one setting: the split tasks, per-split checkpoints, the stage's outputs.

Where it sits: ``python -m stages.evaluate SETTING MODEL`` (the ``evaluate_{b,s}@(setting, model)`` stages) calls
:func:`evaluate_setting` with the splits of ``<paths.splits>/<setting>.json``. For each split a worker
(:mod:`forcelang.pool`: a loky process here or a Dask worker, ``eval.backend``) trains ``MODEL`` on the train rows
(scaled units, seed from :func:`split_seed`), predicts the test rows both ways, maps the predicted impulses back to
newton-seconds with each test trial's own participant ``scale``, scores them with :func:`forcelang.metrics.score`
and returns it all; the stage's process writes each split's checkpoint as its result arrives, then the outputs in
``<paths.eval>/<setting>/<MODEL>/``:

- ``splits.parquet``: setting, split, held_out, model, metric, value — the mean of each metric over a split's test
  trials (5 rows per split);
- ``trials.parquet``: one row per (split, test trial): split, held_out, row, participant, trial, modifier,
  direction (true), pred_modifier, pred_direction, FPAcc, FDAcc, ModSim, DirSim, PhraseSim;
- ``predictions.npz``: ``split`` (m,) str, ``row`` (m,) int64, ``impulse`` float32 (m, 3 * steps) predicted
  phrase->force impulse in N·s, in the order of ``trials.parquet``;
- ``checkpoints/<split>.npz`` + ``<split>.json``: a finished split. The json (written last) holds the split's
  :func:`split_key` and the sha256 of the npz bytes. A rerun reuses a split only when its key matches, so an
  interrupted stage resumes and a changed param, input or line of code refits. Checkpoints of splits that left the
  setting are removed.

The key covers the split's rows, the model's declaration and params section, the binary vector, ``train.threads``
/ ``.precision`` / ``.random_draws`` / ``.device`` / ``.batched`` (as resolved here), the split seed, the content
of every input file, and :func:`code_hash`: the source of the whole ``forcelang`` package (every ``*.py`` under it,
sorted, relative path + bytes). The whole package rather than
``dvc.yaml``'s list of deps or the modules an evaluation imports: it is simple, cannot miss a file (a lazy import,
a new model module, a dep missing from ``dvc.yaml``), and does what a DVC user expects — code changed, recompute.
The cost: an edit anywhere in the package (say ``report.py``) refits every split the next time the stage runs for
another reason. ``stages/evaluate.py`` is not hashed: it only reads the splits, params and paths, all in the key.

A checkpoint whose json matches the key is still checked before it is reused: its npz must hash to the stored
sha256 (so a newer npz left by an interrupted run under an older json is never taken for it), load (no truncation,
no CRC error), hold every array with one entry per test row, and list the split's test rows. One that fails is
discarded with a one-line warning on stderr naming the file, and the split is refitted; :func:`write_outputs`
therefore only reads checked checkpoints.

Results never depend on the number of workers: every split runs with the same torch thread count
(``train.threads``) and its own seed.

With the batched path on (``train.batched``, :func:`batched_fits`: by default on a CUDA device), the stage fits a
neural model's missing splits together in its own process as one stacked model (``forcelang.models.batched``: each
split ends as its own fit would, to float rounding), then scores and checkpoints each split as a worker does
(:func:`fit_and_score_together`); the key holds the resolved ``train.device`` and ``train.batched``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import re
import socket
import sys
import time
import zipfile
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from forcelang import io, metrics
from forcelang.models import architecture, batched, declared, make_model, spec, train_settings
from forcelang.models.base import Translator
from forcelang.models.training import resolve_batched, resolve_device, resolve_precision, set_threads
from forcelang.phrases import BinaryVector, PhraseTable
from forcelang.pool import Pool
from forcelang.progress import bar

CHECKPOINTS = "checkpoints"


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


def split_seed(base_seed: int, setting: str, split_index: int) -> int:
    """Deterministic per-split training seed from the model's ``seed`` param, the setting and the split index."""
    digest = hashlib.sha256(f"{int(base_seed)}|{setting}|{int(split_index)}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def code_hash(package: str | os.PathLike | None = None) -> str:
    """sha256 of the source of the ``forcelang`` package (or the folder ``package``): every ``*.py`` below it
    (``__pycache__`` ignored), in sorted order of the relative path, each as its path and its bytes."""
    root = Path(package) if package is not None else Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts):
        relative = path.relative_to(root).as_posix().encode()
        data = path.read_bytes()
        for part in (relative, data):
            digest.update(len(part).to_bytes(8, "little"))  # length-prefixed: no two file lists hash alike
            digest.update(part)
    return digest.hexdigest()


def split_key(
    *, split: Mapping[str, Any], model: str, params: Mapping[str, Any], hashes: Mapping[str, str], seed: int,
    binary: Mapping[str, Any] | None = None, code: str | None = None,
) -> str:
    """Hash of everything a split's result depends on: rows, the model's declaration and params section, the binary
    vector, threads/precision/draws/device/batching, input contents and the package source (``code``, default
    :func:`code_hash`)."""
    declared, train = spec(params, model), params["train"]
    payload = {
        "binary": binary, "train": split["train"], "test": split["test"], "model": model,
        "architecture": declared.architecture, "encoding": declared.encoding, "params": dict(params[model]),
        "threads": train["threads"], "precision": resolve_precision(train["precision"], train["device"]),
        "random_draws": train["random_draws"], "device": resolve_device(train["device"]),
        "batched": batched_fits(params, model),
        "inputs": dict(sorted(hashes.items())), "seed": seed, "code": code if code is not None else code_hash(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def batched_fits(params: Mapping[str, Any], model: str) -> bool:
    """Whether an evaluation stage fits ``model``'s splits together: ``train.batched`` on the resolved
    ``train.device``, for a model that trains torch nets (``batched.can_fit_together``)."""
    train = params["train"]
    return (resolve_batched(train["batched"], resolve_device(train["device"]))
            and batched.can_fit_together(architecture(spec(params, model).architecture)))


def checkpoint_stem(name: str) -> str:
    """File-safe checkpoint name of a split (participant folder names may hold any character)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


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


def _task_data(task: Mapping[str, Any], data: dict[str, Any] | None = None) -> dict[str, Any]:
    """``data`` when given (a Dask worker is sent the loaded inputs), else the task's inputs read once per process."""
    return data if data is not None else _load_data(task["inputs"], tuple(sorted(task["hashes"].items())))


def task_model(task: Mapping[str, Any], data: dict[str, Any] | None = None) -> Translator:
    """The unfitted model of a task's split: its seed, its phrase vectors."""
    data = _task_data(task, data)
    vectors = BinaryVector.from_config(task["binary"]) if task["binary"] is not None else data["phrase_table"]
    return make_model(task["params"], task["model"], phrase_vectors=vectors, seed=task["seed"])


def training_pairs(task: Mapping[str, Any], data: dict[str, Any] | None = None) -> tuple[np.ndarray, list[tuple[str, str]]]:
    """The impulses and phrases of a task's train rows."""
    data, split = _task_data(task, data), task["split"]
    train = _positions(data, split["train"], split["name"])
    return data["impulse"][train], [data["phrases"][i] for i in train]


def fit_and_score(task: Mapping[str, Any], data: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train on one split's train rows and score its test rows; runs inside a worker and writes nothing. Returns the
    split's checkpoint, ``arrays`` (the npz's) and ``record`` (the json's but the npz's sha256), for the stage's
    process to write (:func:`save_checkpoint`). ``data``: the loaded inputs (a Dask worker is sent them), else read
    from ``task["inputs"]`` once per process."""
    _check_code(task["code"])
    set_threads(int(task["params"]["train"]["threads"]))
    data = _task_data(task, data)  # read before the clock starts
    start = time.perf_counter()
    model = task_model(task, data)
    model.fit(*training_pairs(task, data))
    return score_split(task, model, fit_seconds=time.perf_counter() - start, data=data)


def fit_and_score_together(tasks: Sequence[Mapping[str, Any]], *, desc: str, progress: bool) -> list[dict[str, Any]]:
    """The batched path (:func:`batched_fits`): fit the splits of ``tasks`` (one setting and model) together in this
    process as one stacked model (``forcelang.models.batched``; a GPU is not shared across worker processes), then
    score each split as :func:`fit_and_score` does, returning the same results. Each record's ``fit_seconds`` is the
    batched fit's time divided by the number of splits."""
    set_threads(int(tasks[0]["params"]["train"]["threads"]))
    _task_data(tasks[0])
    start = time.perf_counter()
    models = [task_model(task) for task in tasks]
    batched.fit_together(models, [training_pairs(task) for task in tasks], progress=progress, desc=desc)
    seconds = (time.perf_counter() - start) / len(tasks)
    return [score_split(task, model, fit_seconds=seconds) for task, model in zip(tasks, models)]


def score_split(task: Mapping[str, Any], model: Translator, *, fit_seconds: float,
                data: dict[str, Any] | None = None) -> dict[str, Any]:
    """Score a task's fitted model on its split's test rows: the checkpoint's ``arrays`` and ``record``."""
    data, split = _task_data(task, data), task["split"]
    train = _positions(data, split["train"], split["name"])
    test = _positions(data, split["test"], split["name"])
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
        "key": task["key"], "name": split["name"], "held_out": split["held_out"], "model": task["model"],
        "seed": task["seed"], "n_train": len(train), "n_test": len(test), "fit_seconds": round(fit_seconds, 3),
        "precision": model.params.get("precision") if hasattr(model, "params") else None,  # as resolved here
        "device": getattr(model, "device_", None),  # where a neural model's fit ran
    }
    return {"arrays": arrays, "record": record}


def save_checkpoint(folder: Path, result: Mapping[str, Any]) -> None:
    """Write a finished split's checkpoint from :func:`fit_and_score`'s result: the npz, then the json that vouches
    for it (its sha256 included); each atomically, in the stage's process."""
    record = result["record"]
    stem = checkpoint_stem(record["name"])
    (folder / f"{stem}.json").unlink(missing_ok=True)  # an old json never vouches for the new npz
    io.save_npz(folder / f"{stem}.npz", **result["arrays"])
    io.write_json(folder / f"{stem}.json", {**record, "npz_sha256": io.file_sha256(folder / f"{stem}.npz")})


@functools.cache
def _process_code_hash() -> str:
    return code_hash()


def _check_code(expected: str) -> None:
    """A worker whose forcelang differs from the stage's (another machine, another checkout) would file results
    under a key they do not match: refuse to fit."""
    here = _process_code_hash()
    if here != expected:
        raise RuntimeError(f"worker on {socket.gethostname()} runs other forcelang code ({Path(__file__).parent}, "
                           f"code hash {here[:12]}) than the stage ({expected[:12]}): install the stage's checkout "
                           f"of forcelang there")


CHECKPOINT_ARRAYS = ("row", "impulse", "pred_modifier", "pred_direction", *metrics.METRICS)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names its file."""


def load_checkpoint(folder: Path, stem: str, test_rows: Sequence[int]) -> dict[str, np.ndarray]:
    """The arrays of a split's checkpoint, checked against its json's ``npz_sha256`` and the split's test rows;
    :class:`CheckpointError` naming the file otherwise."""
    meta, path = folder / f"{stem}.json", folder / f"{stem}.npz"
    try:
        expected = io.read_json(meta).get("npz_sha256")
    except (OSError, ValueError, AttributeError) as err:
        raise CheckpointError(f"{meta}: unreadable ({type(err).__name__})") from None
    try:
        content = path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"{path}: unreadable ({type(err).__name__})") from None
    if hashlib.sha256(content).hexdigest() != expected:
        raise CheckpointError(f"{path}: content does not match the sha256 in {meta.name}")
    try:
        arrays = io.load_npz(BytesIO(content))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"{path}: unreadable ({type(err).__name__}: {err})") from None
    missing = [a for a in CHECKPOINT_ARRAYS if a not in arrays]
    if missing:
        raise CheckpointError(f"{path}: missing arrays {missing}")
    rows = np.asarray(test_rows, dtype=np.int64)
    lengths = {a: len(arrays[a]) for a in CHECKPOINT_ARRAYS}
    if set(lengths.values()) != {len(rows)} or not np.array_equal(arrays["row"], rows):
        raise CheckpointError(f"{path}: holds {lengths['row']} rows, not the split's {len(rows)} test rows")
    return arrays


def _reusable(folder: Path, stem: str, key: str, test_rows: Sequence[int]) -> bool:
    """True when the split's checkpoint has ``key`` and passes :func:`load_checkpoint`; a missing json or another
    key (an interrupted split, a change) is silently refitted, a damaged checkpoint with a warning on stderr."""
    meta = folder / f"{stem}.json"
    if not meta.exists():
        return False
    try:
        info = io.read_json(meta)
        if not isinstance(info, dict) or info.get("key") != key:
            return False
    except (OSError, ValueError):
        pass  # load_checkpoint names it
    try:
        load_checkpoint(folder, stem, test_rows)
    except CheckpointError as err:
        print(" ".join(f"warning: discarding checkpoint {err}; refitting split {stem}".split()), file=sys.stderr)
        return False
    return True


@dataclass
class ProtocolProgress:
    """Where the whole protocol (every setting x model of ``eval.settings`` and ``models``) stands, for the
    evaluation bar: splits with a checkpoint, splits in all, and the fit seconds the other stages' missing splits
    will take (each model's mean recorded fit time, one worker). The bar adds this stage's own missing splits."""

    done: int
    total: int
    other_seconds: float

    @classmethod
    def scan(cls, params: Mapping[str, Any], setting: str, model: str) -> "ProtocolProgress":
        paths, models = params["paths"], list(declared(params))
        split_counts = {}
        for s in params["eval"]["settings"]:
            file = Path(paths["splits"]) / f"{s}.json"
            split_counts[s] = len(io.read_json(file).get(s, [])) if file.is_file() else 0
        records = {(s, m): [] for s in split_counts for m in models}
        for (s, m), found in records.items():
            for f in (Path(paths["eval"]) / s / m / CHECKPOINTS).glob("*.json"):
                with contextlib.suppress(OSError, ValueError):
                    found.append(float(io.read_json(f)["fit_seconds"]))
        fits = {m: [t for (_, mm), ts in records.items() if mm == m for t in ts] for m in models}
        known = [t for ts in fits.values() for t in ts]
        fallback = float(np.mean(known)) if known else 0.0
        other = sum(max(split_counts[s] - len(ts), 0) * (float(np.mean(fits[m])) if fits[m] else fallback)
                    for (s, m), ts in records.items() if (s, m) != (setting, model))
        done = sum(min(len(ts), split_counts[s]) for (s, m), ts in records.items() if (s, m) != (setting, model))
        return cls(done=done, total=sum(split_counts.values()) * len(models), other_seconds=other)

    def postfix(self, stage_done: int, stage_left: int, stage_mean: float, workers: int) -> str:
        left = (self.other_seconds + stage_left * stage_mean) / max(workers, 1)
        return f"protocol {self.done + stage_done}/{self.total} splits, ~{left / 60:.0f} min left"


def _run_tasks(tasks: list[dict], *, pool: Pool, data: dict[str, Any] | None, folder: Path, desc: str,
               progress: bool, protocol: ProtocolProgress | None = None) -> None:
    """Fit every task on ``pool``, writing each split's checkpoint here as its result arrives (a killed stage keeps
    every split that finished); ``data``: the loaded inputs to send to the workers, or None (they read the files)."""
    if not tasks:
        return
    seconds: list[float] = []
    with pool.start(len(tasks)) as workers, \
            bar(total=len(tasks), desc=desc, unit="split", disable=None if progress else True) as pbar:
        for result in workers.imap_unordered(fit_and_score, tasks, data):
            save_checkpoint(folder, result)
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
    workers: int | str = "auto",
    progress: bool = True,
    protocol: ProtocolProgress | None = None,
) -> EvalSummary:
    """Evaluate ``model`` (params section ``params[model]``) on ``splits`` of ``setting``; write ``out_dir``.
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
    folder = out / CHECKPOINTS
    folder.mkdir(parents=True, exist_ok=True)
    binary = None
    if not sbert:
        # Over every trial of the data set (the authors' code builds its word list before splitting).
        index = pd.read_parquet(inputs.index, columns=["modifier", "direction"])
        phrases = list(zip(index["modifier"].astype(str), index["direction"].astype(str)))
        binary = BinaryVector.from_params(params, phrases).config
    hashes = inputs.hashes()
    code = code_hash()
    stems = [checkpoint_stem(s["name"]) for s in splits]
    if len(set(stems)) != len(stems):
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
    for i, (split, stem) in enumerate(zip(splits, stems)):
        seed = split_seed(params[model].get("seed", 0), setting, i)  # SVM_KNN has no seed: it draws nothing
        key = split_key(split=split, model=model, params=params, hashes=hashes, seed=seed, binary=binary, code=code)
        if _reusable(folder, stem, key, split["test"]):
            summary.reused.append(split["name"])
            continue
        summary.fitted.append(split["name"])
        tasks.append({"split": dict(split), "model": model, "params": task_params, "seed": seed, "key": key,
                      "binary": binary, "inputs": inputs, "hashes": hashes, "code": code})
    keep = {f"{stem}{ext}" for stem in stems for ext in (".json", ".npz")}
    for stale in folder.iterdir():
        if stale.name not in keep:
            stale.unlink()
    if protocol is not None:
        protocol.done += len(summary.reused)
    if tasks and batched_fits(params, model):
        for result in fit_and_score_together(tasks, desc=f"{setting}/{model} x{len(tasks)}", progress=progress):
            save_checkpoint(folder, result)
    else:
        # Dask workers are sent the loaded inputs (they may be on machines without the files); loky's read them.
        data = _load_data(inputs, tuple(sorted(hashes.items()))) if tasks and pool.backend == "dask" else None
        _run_tasks(tasks, pool=pool, data=data, folder=folder, desc=f"{setting}/{model}", progress=progress,
                   protocol=protocol)
    summary.split_means = write_outputs(setting, model, splits=splits, index_path=inputs.index, out_dir=out)
    return summary


def write_outputs(
    setting: str, model: str, *, splits: Sequence[Mapping[str, Any]], index_path: Path, out_dir: Path
) -> pd.DataFrame:
    """Assemble ``trials.parquet``, ``splits.parquet`` and ``predictions.npz`` from the checkpoints."""
    index = pd.read_parquet(index_path).set_index("row")
    trials, impulses = [], []
    for split in splits:
        arrays = load_checkpoint(out_dir / CHECKPOINTS, checkpoint_stem(split["name"]), split["test"])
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
    io.write_parquet(out_dir / "trials.parquet", table)
    io.write_parquet(out_dir / "splits.parquet", means)
    io.save_npz(out_dir / "predictions.npz", split=table["split"].to_numpy(dtype=str),
                row=table["row"].to_numpy(dtype=np.int64), impulse=np.concatenate(impulses).astype(np.float32))
    return means

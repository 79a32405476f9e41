"""Per-split checkpoints of the evaluation stages: each finished split's results, filed under a key of everything
they depend on, so that an interrupted stage resumes where it stopped and a changed input refits.

Where it sits: :func:`forcelang.evaluate.evaluate_setting` asks a :class:`CheckpointStore` which splits it can
reuse (:meth:`CheckpointStore.reusable`), saves each split as its result arrives (:meth:`CheckpointStore.save`) and
assembles the stage's outputs from the checked arrays (:meth:`CheckpointStore.load`). The evaluation stages keep
their store in ``<paths.checkpoints>/<setting>/<MODEL>/``, outside the stage's DVC output: DVC deletes an output
before it reruns a stage and caches only outputs it may delete, so the checkpoints live beside the pipeline rather
than inside it, and the outputs stay ordinary cached outputs that DVC's run-cache can restore.

A split's checkpoint is two files: ``<split>.npz`` (the predictions and per-trial scores, :data:`ARRAYS`) and
``<split>.json`` (written last: the split's :func:`split_key`, what the fit was, and the sha256 of the npz bytes).
The key covers the split's rows, the model's declaration and params section, the binary vector, ``train.threads``
/ ``.precision`` / ``.random_draws`` / ``.device`` / batching (as resolved where the stage runs), the split seed,
the content of every input file, and :func:`code_hash`, the source of the whole ``forcelang`` package. The whole
package rather than the modules an evaluation imports: it cannot miss a file (a lazy import, a new model module),
and does what a DVC user expects (code changed, recompute), at the cost that an edit anywhere in the package refits
every split the next time its stage runs.

A checkpoint whose json holds the key is still checked before it is reused: its npz must hash to the stored
sha256 (a newer npz left by an interrupted run under an older json is never taken for it), load (no truncation, no
CRC error), hold every array with one entry per test row, and list the split's test rows. One that fails is
discarded with a one-line warning on stderr naming the file, and the split is refitted.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import socket
import sys
import zipfile
from io import BytesIO
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from forcelang import io, metrics
from forcelang.models import architecture, batched, spec
from forcelang.models.training import resolve_batched, resolve_device, resolve_precision

#: The arrays of a split's npz: the test rows, the predicted impulses (N·s), the predicted phrases, the scores.
ARRAYS = ("row", "impulse", "pred_modifier", "pred_direction", *metrics.METRICS)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names its file."""


def code_hash(package: str | os.PathLike | None = None) -> str:
    """sha256 of the source of the ``forcelang`` package (or the folder ``package``): every ``*.py`` below it
    (``__pycache__`` ignored), in sorted order of the relative path, each as its path and its bytes."""
    root = Path(package) if package is not None else Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts):
        for part in (path.relative_to(root).as_posix().encode(), path.read_bytes()):
            digest.update(len(part).to_bytes(8, "little"))  # length-prefixed: no two file lists hash alike
            digest.update(part)
    return digest.hexdigest()


@functools.cache
def _process_code_hash() -> str:
    return code_hash()


def check_code(expected: str) -> None:
    """Refuse to fit in a process whose forcelang differs from the stage's (a Dask worker on another machine or
    checkout): its results would be filed under a key they do not match."""
    here = _process_code_hash()
    if here != expected:
        raise RuntimeError(f"worker on {socket.gethostname()} runs other forcelang code ({Path(__file__).parent}, "
                           f"code hash {here[:12]}) than the stage ({expected[:12]}): install the stage's checkout "
                           f"of forcelang there")


def split_key(*, split: Mapping[str, Any], model: str, params: Mapping[str, Any], hashes: Mapping[str, str],
              seed: int, binary: Mapping[str, Any] | None = None, code: str | None = None) -> str:
    """Hash of everything a split's result depends on: its rows, the model's declaration and params section, the
    binary vector, threads / precision / random draws / device / batching as resolved here, the input contents and
    the package source (``code``, default :func:`code_hash`)."""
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


def stem(name: str) -> str:
    """File-safe checkpoint name of a split (participant folder names may hold any character)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


class CheckpointStore:
    """The checkpoints of one (setting, model) in ``folder``: one npz + json per finished split."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)

    def __repr__(self) -> str:
        return f"CheckpointStore({str(self.folder)!r})"

    def _files(self, name: str) -> tuple[Path, Path]:
        s = stem(name)
        return self.folder / f"{s}.json", self.folder / f"{s}.npz"

    def save(self, arrays: Mapping[str, np.ndarray], record: Mapping[str, Any]) -> None:
        """Write a finished split: the npz, then the json that vouches for it (its sha256 included); each
        atomically. ``record["name"]`` names the split."""
        meta, npz = self._files(record["name"])
        self.folder.mkdir(parents=True, exist_ok=True)
        meta.unlink(missing_ok=True)  # an old json never vouches for the new npz
        io.save_npz(npz, **arrays)
        io.write_json(meta, {**record, "npz_sha256": io.file_sha256(npz)})

    def load(self, name: str, test_rows: Sequence[int]) -> dict[str, np.ndarray]:
        """The arrays of split ``name``, checked against its json's ``npz_sha256`` and the split's test rows;
        :class:`CheckpointError` naming the file otherwise."""
        meta, path = self._files(name)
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
        missing = [a for a in ARRAYS if a not in arrays]
        if missing:
            raise CheckpointError(f"{path}: missing arrays {missing}")
        rows = np.asarray(test_rows, dtype=np.int64)
        lengths = {a: len(arrays[a]) for a in ARRAYS}
        if set(lengths.values()) != {len(rows)} or not np.array_equal(arrays["row"], rows):
            raise CheckpointError(f"{path}: holds {lengths['row']} rows, not the split's {len(rows)} test rows")
        return arrays

    def reusable(self, name: str, key: str, test_rows: Sequence[int]) -> bool:
        """True when split ``name`` has a checkpoint under ``key`` that passes :meth:`load`. A missing json or
        another key (an interrupted split, a change) means a refit, silently; a damaged checkpoint, with a warning
        on stderr."""
        meta, _ = self._files(name)
        if not meta.exists():
            return False
        try:
            info = io.read_json(meta)
            if not isinstance(info, dict) or info.get("key") != key:
                return False
        except (OSError, ValueError):
            pass  # load names it
        try:
            self.load(name, test_rows)
        except CheckpointError as err:
            print(" ".join(f"warning: discarding checkpoint {err}; refitting split {stem(name)}".split()),
                  file=sys.stderr)
            return False
        return True

    def record(self, name: str) -> dict[str, Any]:
        """The json record of split ``name`` (after :meth:`load` has checked it): key, seed, sizes, fit seconds,
        precision and device."""
        return dict(io.read_json(self._files(name)[0]))

    def records(self) -> Iterator[dict[str, Any]]:
        """Every readable json record in the store, finished or left by an interrupted run, unchecked (for
        estimates such as the protocol's time left, never for results)."""
        for meta in sorted(self.folder.glob("*.json")):
            try:
                found = io.read_json(meta)
            except (OSError, ValueError):
                continue
            if isinstance(found, dict):
                yield found

    def keep_only(self, names: Sequence[str]) -> None:
        """Remove the checkpoints of splits that are not in ``names`` (splits that left the setting)."""
        keep = {f"{stem(n)}{ext}" for n in names for ext in (".json", ".npz")}
        if self.folder.is_dir():
            for stale in self.folder.iterdir():
                if stale.name not in keep:
                    stale.unlink()

"""Where the whole evaluation protocol stands: splits checkpointed, splits in all, and the time the missing ones
will take, for the progress bar of each evaluation stage ("protocol 41/300 splits, ~52 min left").

``dvc repro`` runs the evaluation stages one after another, each knowing only its own splits; this reads every
(setting, model) of ``eval.settings`` x ``models`` from the split files and the checkpoint stores
(:mod:`forcelang.checkpoints`) to say how far the protocol is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from forcelang import io
from forcelang.checkpoints import CheckpointStore
from forcelang.models import declared


def store_of(params: Mapping[str, Any], setting: str, model: str) -> CheckpointStore:
    """The checkpoint store of one evaluation stage: ``<paths.checkpoints>/<setting>/<model>``."""
    return CheckpointStore(Path(params["paths"]["checkpoints"]) / setting / model)


@dataclass
class ProtocolProgress:
    """Splits with a checkpoint, splits in all, and the fit seconds the other stages' missing splits will take
    (each model's mean recorded fit time, one worker). The bar adds the running stage's own missing splits."""

    done: int
    total: int
    other_seconds: float

    @classmethod
    def scan(cls, params: Mapping[str, Any], setting: str, model: str) -> "ProtocolProgress":
        """The protocol as seen from the stage ``evaluate@setting-model`` (its own splits are not counted)."""
        paths, models = params["paths"], list(declared(params))
        split_counts = {}
        for s in params["eval"]["settings"]:
            file = Path(paths["splits"]) / f"{s}.json"
            split_counts[s] = len(io.read_json(file).get(s, [])) if file.is_file() else 0
        records = {(s, m): [float(r["fit_seconds"]) for r in store_of(params, s, m).records() if "fit_seconds" in r]
                   for s in split_counts for m in models}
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

"""Train/test splits of the experiments (docs/method.md §7, plus ``loso``), made once so that every model sees the same ones.

Where it sits: the ``splits@SETTING`` stage reads ``paths.index`` and the ``eval:`` params and writes
``<paths.splits>/<setting>.json`` = ``{setting: [{"name", "held_out", "train": [row...], "test": [row...]}]}``; every
``evaluate_*@(setting, model)`` stage reads it. Rows are the ``row`` ids of the index (sorted lists).

- ``in_distribution``: ``seeds`` random splits of all rows, ``test_fraction`` of them (at least one) in test;
  split ``i`` is drawn from ``numpy.random.default_rng([seed, i])``, so adding seeds never changes earlier ones.
- ``ood_modifier``: per modifier present in the data (or each listed word): test = the trials with that modifier,
  train = all other trials. The empty modifier is never held out.
- ``ood_direction``: the same per MVV direction label, matched exactly: holding out ``left`` keeps
  ``forward-left`` and ``left-up`` trials in training.
- ``loso``: per participant (or each listed one): test = that participant's trials, train = everyone else's.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from forcelang import vocab

SETTINGS: tuple[str, ...] = ("in_distribution", "ood_modifier", "ood_direction", "loso")
#: The settings whose splits each hold out one word (or participant), with what the held-out value is called: the
#: report draws one row per split for them.
HELD_OUT: dict[str, str] = {"ood_modifier": "held-out modifier", "ood_direction": "held-out direction",
                            "loso": "held-out participant"}


def _split(name: str, held_out: str | None, train: np.ndarray, test: np.ndarray, setting: str) -> dict[str, Any]:
    if len(train) == 0 or len(test) == 0:
        side = "train" if len(train) == 0 else "test"
        raise ValueError(f"splits: {setting} split {name!r} has an empty {side} side ({len(train)} train, "
                         f"{len(test)} test trials)")
    return {"name": name, "held_out": held_out, "train": sorted(int(r) for r in train),
            "test": sorted(int(r) for r in test)}


def in_distribution_splits(rows: np.ndarray, *, seeds: int, test_fraction: float, seed: int) -> list[dict]:
    if not 0.0 < float(test_fraction) < 1.0:
        raise ValueError(f"eval.in_distribution.test_fraction must be in (0, 1), got {test_fraction!r}")
    if int(seeds) < 1:
        raise ValueError(f"eval.in_distribution.seeds must be >= 1, got {seeds!r}")
    n_test = max(1, int(round(float(test_fraction) * len(rows))))
    out = []
    for i in range(int(seeds)):
        perm = np.random.default_rng([int(seed), i]).permutation(rows)
        out.append(_split(f"seed{i:02d}", None, perm[n_test:], perm[:n_test], "in_distribution"))
    return out


def _words(spec: Any, present: Sequence[str], allowed: Sequence[str], setting: str, what: str) -> list[str]:
    if spec == "all":
        return [w for w in allowed if w in set(present)]
    if isinstance(spec, str) or not isinstance(spec, Sequence):
        raise ValueError(f"eval.{setting}.{what}: expected 'all' or a list, got {spec!r}")
    words = [str(w) for w in spec]
    unknown = [w for w in words if w not in allowed]
    if unknown:
        raise ValueError(f"eval.{setting}.{what}: unknown {unknown!r}; expected some of {', '.join(allowed)}")
    absent = [w for w in words if w not in set(present)]
    if absent:
        raise ValueError(f"eval.{setting}.{what}: {absent!r} occur in no trial of the data set, nothing to test")
    return words


def held_out_splits(index: pd.DataFrame, *, column: str, values: Sequence[str], setting: str) -> list[dict]:
    rows = index["row"].to_numpy()
    mask_of = index[column].astype(str).to_numpy()
    return [_split(v, v, rows[mask_of != v], rows[mask_of == v], setting) for v in values]


def make_splits(index: pd.DataFrame, setting: str, *, seed: int, options: Mapping[str, Any]) -> list[dict]:
    """The splits of ``setting`` (the content of ``<setting>.json`` under its key); ``options`` is the setting's
    ``eval.<setting>`` params section and ``seed`` is ``eval.seed``."""
    missing = [c for c in ("row", "participant", "modifier", "direction") if c not in index.columns]
    if missing:
        raise ValueError(f"index.parquet: missing columns {missing}")
    if index["row"].duplicated().any():
        raise ValueError("index.parquet: duplicate row ids")
    if setting not in SETTINGS:
        raise ValueError(f"eval.settings: unknown {setting!r}; expected some of {', '.join(SETTINGS)}")
    if setting == "in_distribution":
        splits = in_distribution_splits(index["row"].to_numpy(), seeds=options["seeds"],
                                        test_fraction=options["test_fraction"], seed=seed)
    elif setting in ("ood_modifier", "ood_direction"):
        column, vocabulary = ("modifier", vocab.MODIFIERS) if setting == "ood_modifier" else ("direction",
                                                                                            vocab.DIRECTIONS)
        words = _words(options["words"], index[column].tolist(), vocabulary, setting, "words")
        splits = held_out_splits(index, column=column, values=words, setting=setting)
    else:
        present = sorted(index["participant"].astype(str).unique())
        people = _words(options["participants"], present, present, setting, "participants")
        splits = held_out_splits(index, column="participant", values=people, setting=setting)
    if not splits:
        raise ValueError(f"splits: setting {setting!r} has no split (no held-out word present in the data)")
    return splits

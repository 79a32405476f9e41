"""The translator interface every model implements (SPEC §5) and the small helpers their save/load share.

Where it sits: ``make_model`` (``forcelang.models``) builds a :class:`Translator` from its ``params.yaml`` section; the
``train`` and ``evaluate`` stages call :meth:`Translator.fit`, the two translation directions, and :meth:`save`;
``load_model`` reads ``config.json`` in a model folder and calls the right class's :meth:`load`.

Shapes and units: ``impulse`` is float32 ``(n, 768)`` = ``[Jx, Jy, Jz]`` in the training units (scaled N·s);
``phrases`` are ``(modifier, direction)`` pairs with ``""`` for an empty word. Learned state ends in ``_``
(scikit-learn style); ``__init__`` only stores keyword-only params.
"""

from __future__ import annotations

import abc
import importlib.metadata
import os
import platform
from pathlib import Path
from typing import Any, ClassVar, Sequence

import numpy as np

from forcelang import io
from forcelang.vocab import Phrase

FORCE_DIM = 768
CONFIG_FILE = "config.json"
PHRASE_TABLE_FILE = "phrase_table.npz"


class Translator(abc.ABC):
    """force <-> phrase translator: ``fit`` on paired data, then translate either way."""

    #: SPEC §5 model name, also the ``params.yaml`` section and the ``models/<name>/`` folder.
    name: ClassVar[str]
    #: ``"binary"`` (the 62-d one-hot phrase vector) or ``"sbert"`` (vectors from a ``PhraseTable``).
    phrase_encoding: ClassVar[str]

    @abc.abstractmethod
    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "Translator":
        """Learn both directions from paired trials; returns ``self``."""

    @abc.abstractmethod
    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        """The phrase of each impulse profile."""

    @abc.abstractmethod
    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """float32 ``(n, 768)`` impulse profiles, in the units ``fit`` was given."""

    @abc.abstractmethod
    def save(self, path: str | os.PathLike) -> None:
        """Write ``config.json`` and the learned state as plain files into the folder ``path``."""

    @classmethod
    @abc.abstractmethod
    def load(cls, path: str | os.PathLike) -> "Translator":
        """Rebuild a fitted model written by :meth:`save`; its predictions equal the saved model's exactly."""

    @property
    @abc.abstractmethod
    def config(self) -> dict[str, Any]:
        """What ``config.json`` holds: at least ``name``, ``phrase_encoding``, ``params`` and ``versions``."""


def check_impulse(impulse: np.ndarray, *, what: str = "impulse") -> np.ndarray:
    """``impulse`` as a C-contiguous float32 ``(n, 768)`` array, or a ``ValueError`` saying what was expected."""
    arr = np.asarray(impulse)
    if arr.ndim != 2 or arr.shape[1] != FORCE_DIM:
        raise ValueError(f"{what} must have shape (n, {FORCE_DIM}) = [Jx, Jy, Jz] per trial, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise ValueError(f"{what}: row {bad} holds a NaN or infinite value")
    return np.ascontiguousarray(arr, dtype=np.float32)


def check_pairs(impulse: np.ndarray, phrases: Sequence[Phrase]) -> tuple[np.ndarray, list[Phrase]]:
    """Validated training pairs: as many phrases as impulse rows, each a ``(modifier, direction)`` pair."""
    impulse = check_impulse(impulse)
    phrases = [tuple(p) for p in phrases]
    if len(phrases) != len(impulse):
        raise ValueError(f"fit: {len(impulse)} impulse rows but {len(phrases)} phrases; expected one phrase per row")
    if len(phrases) == 0:
        raise ValueError("fit: no training trials")
    bad = next((i for i, p in enumerate(phrases) if len(p) != 2), None)
    if bad is not None:
        raise ValueError(f"fit: phrase {bad} is {phrases[bad]!r}, expected a (modifier, direction) pair")
    return impulse, phrases  # type: ignore[return-value]


def library_versions() -> dict[str, str]:
    """Versions recorded in ``config.json`` so a loaded model says what it was made with."""
    versions = {"python": platform.python_version()}
    for dist in ("forcelang", "numpy", "torch", "safetensors", "scikit-learn", "skops"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


def write_config(path: str | os.PathLike, config: dict[str, Any]) -> None:
    io.write_json(Path(path) / CONFIG_FILE, config)


def read_config(path: str | os.PathLike, *, expect: str | None = None) -> dict[str, Any]:
    """``config.json`` of the model folder ``path``; with ``expect``, checks the model name matches."""
    file = Path(path) / CONFIG_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no model config (expected a folder written by Translator.save)")
    config = io.read_json(file)
    if not isinstance(config, dict) or "name" not in config:
        raise ValueError(f"{file}: expected a JSON object with a 'name' key")
    if expect is not None and config["name"] != expect:
        raise ValueError(f"{file}: holds model {config['name']!r}, expected {expect!r}")
    return config

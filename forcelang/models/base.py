"""The translator interface every model implements (docs/method.md §5), and the checks and config files all models share.

Where it sits: ``forcelang.models.make_model`` builds a :class:`Translator` from its ``params.yaml`` section; the
``train`` and ``evaluate`` stages call :meth:`Translator.fit`, the two translation directions, and :meth:`save`;
``forcelang.models.load_model`` reads ``config.json`` in a model folder and calls its architecture's :meth:`load`.

Shapes and units: ``impulse`` is float32 ``(n, 3 * steps)`` = ``[Jx, Jy, Jz]`` in the training units (scaled N·s),
``steps`` being ``preprocess.steps`` of the data the model was fitted on; ``phrases`` are ``(modifier, direction)``
label pairs with ``""`` for an empty word. Learned state ends in ``_`` (scikit-learn style); ``__init__`` only
stores keyword-only hyperparameters.
"""

from __future__ import annotations

import abc
import importlib.metadata
import os
import platform
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from forcelang import io
from forcelang.phrases import BinaryVector, PhraseTable
from forcelang.vocab import Phrase

CONFIG_FILE = "config.json"
PHRASE_TABLE_FILE = "phrase_table.npz"

#: How a model's phrases become vectors: the binary phrase vector, or an SBERT phrase table.
PhraseVectors = BinaryVector | PhraseTable


class Translator(abc.ABC):
    """force <-> phrase translator: ``fit`` on paired data, then translate either way.

    ``name`` is the model name (docs/method.md §5) (``DAE_B``), also its ``params.yaml`` section and its ``models/<name>/`` folder;
    ``phrase_vectors`` says how it sees phrases (a :class:`BinaryVector` for the ``binary`` models, a
    :class:`PhraseTable` for the ``sbert`` ones, as ``params.yaml``'s ``models`` declares).
    """

    name: str
    phrase_vectors: PhraseVectors

    @property
    def encoding(self) -> str:
        """``"binary"`` or ``"sbert"``."""
        return "binary" if isinstance(self.phrase_vectors, BinaryVector) else "sbert"

    @abc.abstractmethod
    def fit(self, impulse: np.ndarray, phrases: Sequence[Phrase], *, progress: bool = False) -> "Translator":
        """Learn both directions from paired trials; returns ``self``."""

    @abc.abstractmethod
    def force_to_phrase(self, impulse: np.ndarray) -> list[Phrase]:
        """The phrase of each impulse profile."""

    @abc.abstractmethod
    def phrase_to_force(self, phrases: Sequence[Phrase]) -> np.ndarray:
        """float32 ``(n, 3 * steps)`` impulse profiles, in the units ``fit`` was given."""

    @abc.abstractmethod
    def save(self, path: str | os.PathLike) -> None:
        """Write ``config.json`` and the learned state as plain files into the folder ``path``."""

    @classmethod
    @abc.abstractmethod
    def load(cls, path: str | os.PathLike) -> "Translator":
        """Rebuild a fitted model written by :meth:`save`; its predictions equal the saved model's exactly."""


def check_impulse(impulse: np.ndarray, *, force_dim: int | None = None, what: str = "impulse") -> np.ndarray:
    """``impulse`` as a C-contiguous float32 ``(n, 3 * steps)`` array, or a ``ValueError`` saying what was expected.

    ``force_dim`` (a fitted model's ``3 * steps``) pins the width; without it any multiple of 3 is accepted.
    """
    arr = np.asarray(impulse)
    if arr.ndim != 2 or (arr.shape[1] != force_dim if force_dim else arr.shape[1] % 3 or arr.shape[1] == 0):
        width = force_dim or "3 * steps"
        raise ValueError(f"{what} must have shape (n, {width}) = [Jx, Jy, Jz] per trial, got {arr.shape}")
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


def check_fitted(model: Translator) -> None:
    if not hasattr(model, "force_dim_"):
        raise RuntimeError(f"{model.name} is not fitted: call fit() or load() first")


def library_versions() -> dict[str, str]:
    """Versions recorded in ``config.json`` so a loaded model says what it was made with."""
    versions = {"python": platform.python_version()}
    for dist in ("forcelang", "numpy", "torch", "safetensors", "scikit-learn", "skops"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


def save_config(model: Translator, path: str | os.PathLike, *, architecture: str, params: dict[str, Any],
                **learned: Any) -> None:
    """Write ``config.json`` (name, architecture, hyperparameters, learned sizes, versions) and the phrase vectors:
    a binary model's word list inside the config, an SBERT model's table as ``phrase_table.npz`` beside it, so a
    loaded model decodes without SBERT."""
    path = Path(path)
    config: dict[str, Any] = {"name": model.name, "architecture": architecture, "encoding": model.encoding,
                              "params": params, **learned, "versions": library_versions()}
    if isinstance(model.phrase_vectors, BinaryVector):
        config["binary"] = model.phrase_vectors.config
    else:
        config["phrase_model"] = model.phrase_vectors.model
        model.phrase_vectors.save_npz(path / PHRASE_TABLE_FILE)
    io.write_json(path / CONFIG_FILE, config)


def read_config(path: str | os.PathLike) -> dict[str, Any]:
    """``config.json`` of the model folder ``path``."""
    file = Path(path) / CONFIG_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no model config (expected a folder written by Translator.save)")
    try:
        config = io.read_json(file)
    except ValueError as err:  # json.JSONDecodeError, a bad encoding
        raise io.InputError(f"{file}: not a readable model config ({err}); retrain the model (`dvc repro`)") from None
    if not isinstance(config, dict) or not {"name", "architecture", "params"} <= set(config):
        raise io.InputError(f"{file}: expected a JSON object with 'name', 'architecture' and 'params' keys "
                            "(a model folder written before the architectures were named: rerun `dvc repro`)")
    return config


def load_phrase_vectors(path: str | os.PathLike, config: dict[str, Any]) -> PhraseVectors:
    """The phrase vectors :func:`save_config` wrote for the model in folder ``path``."""
    if config.get("encoding") == "binary":
        return BinaryVector.from_config(config["binary"])
    table = Path(path) / PHRASE_TABLE_FILE
    if not table.is_file():
        raise FileNotFoundError(f"{table}: missing (an SBERT model's folder keeps its phrase table)")
    return PhraseTable.from_npz(table)

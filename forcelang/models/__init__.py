"""The five translators of SPEC §5 by name, and the two ways to get one: build from params or load from a folder.

Where it sits: the ``train`` and ``evaluate`` stages call :func:`make_model` with a model's ``params.yaml`` section;
``translate`` / ``describe`` call :func:`load_model` on ``models/<NAME>/``. ``*_S`` models need the ``PhraseTable``
of the embed stage (``data/processed/phrase_embeddings.npz``) and keep a copy in their folder.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Mapping

from forcelang.models.base import Translator, read_config
from forcelang.models.dae import DAE_B, DAE_S
from forcelang.models.dmlp import DMLP_B, DMLP_S
from forcelang.models.nets import TorchTranslator
from forcelang.models.svm_knn import SvmKnn
from forcelang.phrases import BinaryVector, PhraseTable

MODELS: dict[str, type[Translator]] = {
    "SVM_KNN": SvmKnn,
    "DMLP_B": DMLP_B,
    "DMLP_S": DMLP_S,
    "DAE_B": DAE_B,
    "DAE_S": DAE_S,
}


def model_class(name: str) -> type[Translator]:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; expected one of {', '.join(MODELS)}") from None


def make_model(
    name: str,
    params: Mapping[str, Any],
    *,
    phrase_table: PhraseTable | None = None,
    binary: BinaryVector | None = None,
    seed: int | None = None,
    precision: str | None = None,
) -> Translator:
    """An unfitted ``name`` model from its params section (e.g. ``params["DAE_S"]``).

    ``seed`` overrides ``params["seed"]`` (one seed per evaluation split); ``precision`` (``train.precision``:
    ``fp32`` or ``bf16``) overrides ``params.get("precision")`` for the neural models. ``phrase_table`` is required
    by the ``*_S`` models and ignored by the others; ``binary`` (the data set's binary phrase vector, see
    :func:`binary_vector`) is used by the binary ones (``SVM_KNN``, ``*_B``), which otherwise build it from their
    training phrases.
    """
    cls = model_class(name)
    params = dict(params or {})
    binary = binary if cls.phrase_encoding == "binary" else None
    if not issubclass(cls, TorchTranslator):
        return cls(**params, binary=binary)
    if seed is not None:
        params["seed"] = int(seed)
    if precision is not None:
        params["precision"] = precision
    table = phrase_table if cls.phrase_encoding == "sbert" else None
    return cls.from_params(params, phrase_table=table, binary=binary)


def binary_vector(params: Mapping[str, Any], phrases) -> BinaryVector:
    """The binary phrase vector that ``params["binary"]["vector"]`` names, over the words of ``phrases`` (every
    trial of the data set, so that a held-out word keeps its slot, as in the authors' code)."""
    return BinaryVector.from_params(params, phrases)


def load_model(path: str | os.PathLike) -> Translator:
    """The fitted model saved in folder ``path`` (its class is named in ``config.json``)."""
    return model_class(read_config(path)["name"]).load(path)


def save_model(model: Translator, path: str | os.PathLike) -> Path:
    """Save ``model`` into folder ``path`` atomically: written to a temporary sibling folder, then renamed into
    place, so a crash leaves either the previous model or the new one, never a mix."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    old = path.parent / f"{tmp.name}.old"
    try:
        model.save(tmp)
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
    return path


__all__ = ["MODELS", "Translator", "binary_vector", "load_model", "make_model", "model_class", "save_model"]

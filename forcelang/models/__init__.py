"""The translators ``params.yaml`` declares, and the two ways to get one: build from params or load from a folder.

``params.yaml``'s ``models`` section declares every translator once, as ``NAME: architecture`` under its phrase
encoding::

    models:
      binary: {SVM_KNN: svm_knn, DMLP_B: dmlp, DAE_B: dae}   # the binary phrase vector (section `binary`)
      sbert: {DMLP_S: dmlp, DAE_S: dae}                      # SBERT vectors of the embed stage's phrase table

``NAME`` is the model name (docs/method.md §5), its hyperparameter section in ``params.yaml``, its ``models/NAME/`` folder and its
stages (``train_b@NAME``, ``evaluate_b@SETTING-NAME``; ``_s`` for SBERT). ``architecture`` names the module
``forcelang/models/<architecture>.py``, whose ``MODEL`` class implements :class:`~forcelang.models.base.Translator`.
``dvc.yaml``'s matrices, the stages, the round trip and the report all read the models from here.

Where it sits: the ``train`` and ``evaluate`` stages call :func:`make_model`; ``translate`` / ``describe`` and the
``roundtrip`` stage call :func:`load_model` on ``models/<NAME>/``.
"""

from __future__ import annotations

import importlib
import inspect
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from forcelang.models.base import PhraseVectors, Translator, read_config
from forcelang.phrases import BinaryVector, PhraseTable
from forcelang.vocab import Phrase

ENCODINGS = ("binary", "sbert")


@dataclass(frozen=True)
class ModelSpec:
    """One declared translator: its name, its architecture module and its phrase encoding."""

    name: str
    architecture: str
    encoding: str


def declared(params: Mapping[str, Any]) -> dict[str, ModelSpec]:
    """Every model of ``params["models"]``, in the report's order: by architecture (in order of first
    declaration), binary before SBERT -- SVM_KNN, DMLP_B, DMLP_S, DAE_B, DAE_S as shipped."""
    section = params.get("models")
    if not isinstance(section, Mapping) or not set(section) <= set(ENCODINGS):
        raise ValueError(f"params.yaml: 'models' must map {' and '.join(ENCODINGS)} to {{NAME: architecture}}, "
                         f"got {section!r}")
    specs = [ModelSpec(str(name), str(arch), encoding)
             for encoding in ENCODINGS for name, arch in (section.get(encoding) or {}).items()]
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"params.yaml: a model is declared twice under 'models': {names}")
    missing = [n for n in names if not isinstance(params.get(n), Mapping)]
    if missing:
        raise ValueError(f"params.yaml: models {missing} are declared under 'models' but have no params section")
    first = {}
    for s in specs:
        first.setdefault(s.architecture, len(first))
    return {s.name: s for s in sorted(specs, key=lambda s: (first[s.architecture], ENCODINGS.index(s.encoding)))}


def spec(params: Mapping[str, Any], name: str) -> ModelSpec:
    models = declared(params)
    if name not in models:
        raise ValueError(f"unknown model {name!r}; params.yaml declares {', '.join(models)}")
    return models[name]


def architecture(module: str) -> type[Translator]:
    """The ``MODEL`` class of ``forcelang/models/<module>.py``."""
    try:
        cls = importlib.import_module(f"forcelang.models.{module}").MODEL
    except (ModuleNotFoundError, AttributeError):
        raise ValueError(f"architecture {module!r}: expected forcelang/models/{module}.py defining MODEL") from None
    return cls


def phrase_vectors(params: Mapping[str, Any], name: str, data_phrases: Sequence[Phrase],
                   phrase_table: str | os.PathLike) -> PhraseVectors:
    """How model ``name`` sees phrases: a binary model the vector ``binary.vector`` names over the words of
    ``data_phrases`` (every trial of the data set, so that a held-out word keeps its slot, as in the authors' code);
    an SBERT model the embed stage's table in the file ``phrase_table``."""
    if spec(params, name).encoding == "binary":
        return BinaryVector.from_params(params, data_phrases)
    return PhraseTable.from_npz(phrase_table)


TRAIN_KEYS = ("precision", "random_draws", "device")  # what a neural model takes from params.yaml's `train`


def train_settings(params: Mapping[str, Any], name: str) -> dict[str, Any]:
    """The ``train`` keys (:data:`TRAIN_KEYS`) model ``name``'s architecture takes, with their params values: ``{}``
    for a model that trains no torch net (SVM_KNN)."""
    taken = inspect.signature(architecture(spec(params, name).architecture).__init__).parameters
    return {key: params["train"][key] for key in TRAIN_KEYS if key in taken}


def make_model(params: Mapping[str, Any], name: str, *, phrase_vectors: PhraseVectors,
               seed: int | None = None) -> Translator:
    """An unfitted model ``name`` from its params section, ``train.precision`` (the model resolves ``auto`` on this
    machine, :func:`~forcelang.models.training.resolve_precision`), ``train.random_draws`` and ``train.device``
    (resolved when it fits) for the neural ones, and its phrase vectors (:func:`phrase_vectors`). ``seed`` overrides
    the section's ``seed`` (one seed per evaluation split).

    The section must hold exactly the hyperparameters its architecture takes (``lambda`` is spelled ``lambda_`` in
    Python): a missing or unknown key is a ``ValueError`` naming it.
    """
    model = spec(params, name)
    cls = architecture(model.architecture)
    if (model.encoding == "binary") != isinstance(phrase_vectors, BinaryVector):
        raise ValueError(f"{name} is declared under models.{model.encoding} but was given "
                         f"{type(phrase_vectors).__name__} phrase vectors")
    kwargs = {("lambda_" if k == "lambda" else k): v for k, v in params[name].items()}
    taken = {k: p for k, p in inspect.signature(cls.__init__).parameters.items()
             if k not in ("self", "name", "phrase_vectors")}
    kwargs.update(train_settings(params, name))
    if seed is not None and "seed" in taken:
        kwargs["seed"] = int(seed)
    unknown = sorted(set(kwargs) - set(taken))
    missing = sorted(k for k, p in taken.items() if p.default is inspect.Parameter.empty and k not in kwargs)
    if unknown or missing:
        raise ValueError(f"params.yaml section {name} (architecture {model.architecture}): "
                         + "; ".join(s for s in (f"unknown keys {unknown}" if unknown else "",
                                                 f"missing keys {missing}" if missing else "") if s)
                         + f"; it takes {sorted(k for k in taken if k not in TRAIN_KEYS)}")
    return cls(name=name, phrase_vectors=phrase_vectors, **kwargs)


def load_model(path: str | os.PathLike) -> Translator:
    """The fitted model saved in folder ``path`` (its architecture is named in ``config.json``)."""
    return architecture(read_config(path)["architecture"]).load(path)


def save_model(model: Translator, path: str | os.PathLike) -> Path:
    """Save ``model`` into folder ``path`` atomically: written to a temporary sibling folder, then renamed into
    place, so a crash leaves either the previous model or the new one, never a mix. Temporary siblings a killed
    save left behind (``.<name>.*``) are removed first."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for leftover in path.parent.glob(f".{path.name}.*"):
        shutil.rmtree(leftover, ignore_errors=True)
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


__all__ = ["ENCODINGS", "ModelSpec", "Translator", "architecture", "declared", "load_model", "make_model",
           "phrase_vectors", "save_model", "spec"]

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

import ast
import functools
import importlib
import inspect
import keyword
import os
import shutil
import tempfile
import typing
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
NOT_HYPERPARAMETERS = ("self", "name", "phrase_vectors", *TRAIN_KEYS)  # the other arguments of a MODEL's __init__


def params_key(argument: str) -> str:
    """The params.yaml key of a MODEL's ``__init__`` argument: ``lambda`` for ``lambda_`` (a Python keyword with the
    usual trailing underscore), every other name as it is."""
    bare = argument.removesuffix("_")
    return bare if argument.endswith("_") and keyword.iskeyword(bare) else argument


def argument_name(key: str) -> str:
    """The ``__init__`` argument of the params.yaml key ``key`` (:func:`params_key` the other way)."""
    return f"{key}_" if keyword.iskeyword(key) else key


@dataclass(frozen=True)
class Hyperparameter:
    """One key of a model's params section, as its architecture's ``MODEL.__init__`` declares it: the argument's
    annotation (constraints included, ``Annotated[int, Ge(1)]``), and its default when it has one."""

    key: str
    annotation: Any
    required: bool
    default: Any = None


#: What a MODEL's ``__init__`` annotations may use to be read without importing the module (:func:`hyperparameters`).
_LIGHT_MODULES = ("typing", "collections.abc", "annotated_types")


@functools.cache
def hyperparameters(module: str) -> dict[str, Hyperparameter]:
    """The params section of architecture ``module``: the keyword arguments of its ``MODEL``'s ``__init__`` but
    :data:`NOT_HYPERPARAMETERS`, by :func:`params_key`, in their order.

    Read from the source of ``forcelang/models/<module>.py`` when its annotations and defaults need nothing but
    builtins, ``typing``, ``annotated_types`` and the module's own literal constants (``Literal[CONTRASTIVE]``): so
    that checking params.yaml imports no torch or scikit-learn. Otherwise (``MODEL`` defined some other way, an
    annotation naming another module's type) from the imported class, which says the same, slower."""
    path = Path(__file__).with_name(f"{module}.py")
    if not module.isidentifier() or not path.is_file():
        raise ValueError(f"architecture {module!r}: expected forcelang/models/{module}.py defining MODEL")
    found = _source_hyperparameters(path)
    if found is not None:
        return found
    init = architecture(module).__init__
    hints = typing.get_type_hints(init, include_extras=True)
    return {params_key(name): Hyperparameter(params_key(name), hints.get(name, Any),
                                             p.default is inspect.Parameter.empty,
                                             None if p.default is inspect.Parameter.empty else p.default)
            for name, p in inspect.signature(init).parameters.items() if name not in NOT_HYPERPARAMETERS}


def _source_hyperparameters(path: Path) -> dict[str, Hyperparameter] | None:
    """:func:`hyperparameters` from the module's source, None where it cannot be read so."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: dict[str, Any] = {"None": None, **{t.__name__: t for t in (int, float, str, bool, list, tuple, dict)}}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.module in _LIGHT_MODULES and node.level == 0:
            imported = importlib.import_module(node.module)
            names.update({a.asname or a.name: getattr(imported, a.name) for a in node.names if a.name != "*"})
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("forcelang.") and node.level == 0:
            constants = _literal_constants(Path(__file__).parents[2].joinpath(*node.module.split(".")))
            names.update({a.asname or a.name: constants[a.name] for a in node.names if a.name in constants})
        elif isinstance(node, ast.Import):
            names.update({a.asname or a.name: importlib.import_module(a.name) for a in node.names
                          if a.name in _LIGHT_MODULES and (a.asname or "." not in a.name)})
    names.update(_literal_constants(path.with_suffix("")))
    model = next((node.value.id for node in tree.body if isinstance(node, ast.Assign) and len(node.targets) == 1
                  and isinstance(node.targets[0], ast.Name) and node.targets[0].id == "MODEL"
                  and isinstance(node.value, ast.Name)), None)
    cls = next((node for node in tree.body if isinstance(node, ast.ClassDef) and node.name == model), None)
    init = next((f for f in getattr(cls, "body", []) if isinstance(f, ast.FunctionDef) and f.name == "__init__"), None)
    if init is None or init.args.vararg or init.args.kwarg:
        return None
    positional = init.args.posonlyargs + init.args.args
    defaults = dict(zip([a.arg for a in positional][len(positional) - len(init.args.defaults):], init.args.defaults))
    defaults.update({a.arg: d for a, d in zip(init.args.kwonlyargs, init.args.kw_defaults) if d is not None})
    found = {}
    for argument in positional + init.args.kwonlyargs:
        if argument.arg in NOT_HYPERPARAMETERS:
            continue
        try:
            annotation = Any if argument.annotation is None else eval(  # noqa: S307 (names: only the above)
                compile(ast.Expression(argument.annotation), str(path), "eval"), {"__builtins__": {}}, names)
            default = ast.literal_eval(defaults[argument.arg]) if argument.arg in defaults else None
        except Exception:
            return None
        key = params_key(argument.arg)
        found[key] = Hyperparameter(key, annotation, argument.arg not in defaults, default)
    return found


@functools.cache
def _literal_constants(module: Path) -> dict[str, Any]:
    """The top-level constants of the module file ``<module>.py`` that are literals (``CONTRASTIVE = ("infonce",
    "margin")``), read from its source; a module that is not there has none."""
    path = module / "__init__.py" if module.is_dir() else module.with_suffix(".py")
    if not path.is_file():
        return {}
    constants = {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign) and node.value is not None else []
        if len(targets) == 1 and isinstance(targets[0], ast.Name):
            try:  # a constant that is no literal (frozenset(...), a dict of classes) stays unknown
                constants[targets[0].id] = ast.literal_eval(node.value)
            except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
                pass
    return constants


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

    The section must hold exactly the hyperparameters its architecture takes (:func:`hyperparameters`; ``lambda``
    is the argument ``lambda_``): a missing or unknown key is a ``ValueError`` naming it as params.yaml spells it.
    """
    model = spec(params, name)
    cls = architecture(model.architecture)
    if (model.encoding == "binary") != isinstance(phrase_vectors, BinaryVector):
        raise ValueError(f"{name} is declared under models.{model.encoding} but was given "
                         f"{type(phrase_vectors).__name__} phrase vectors")
    kwargs = {argument_name(k): v for k, v in params[name].items()}
    taken = {k: p for k, p in inspect.signature(cls.__init__).parameters.items()
             if k not in ("self", "name", "phrase_vectors")}
    kwargs.update(train_settings(params, name))
    if seed is not None and "seed" in taken:
        kwargs["seed"] = int(seed)
    unknown = sorted(params_key(k) for k in set(kwargs) - set(taken))
    missing = sorted(params_key(k) for k, p in taken.items()
                     if p.default is inspect.Parameter.empty and k not in kwargs)
    if unknown or missing:
        raise ValueError(f"params.yaml section {name} (architecture {model.architecture}): "
                         + "; ".join(s for s in (f"unknown keys {unknown}" if unknown else "",
                                                 f"missing keys {missing}" if missing else "") if s)
                         + f"; it takes {sorted(params_key(k) for k in taken if k not in TRAIN_KEYS)}")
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


__all__ = ["ENCODINGS", "Hyperparameter", "ModelSpec", "Translator", "architecture", "argument_name", "declared",
           "hyperparameters", "load_model", "make_model", "params_key", "phrase_vectors", "save_model", "spec"]

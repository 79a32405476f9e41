"""The trained translators as MLflow models: logged by the ``train@MODEL`` stages, registered as
``forcelang-<MODEL>``, loaded with ``mlflow.pyfunc.load_model`` and served by ``mlflow models serve``.

Where it sits: at the end of ``train_{b,s}@MODEL -> models/<MODEL>/``, beside :class:`~forcelang.translate
.ForceLanguage`, which does the work. A logged model holds

- ``artifacts/<MODEL>/``: the model folder the train stage wrote (``config.json`` + ``weights.safetensors`` or the
  SVM's ``.skops`` files, ``phrase_table.npz`` for an SBERT model) -- never a pickle;
- ``artifacts/forcelang.json``: what :class:`ForceLanguage` needs beside the weights (the params it translates with and
  the reference scale in newtons of the project that trained it), and which encoder maps open-vocabulary text;
- ``artifacts/encoder/`` when ``tracking.model_encoder`` is ``bundle``: the sentence-transformers folder itself;
- the model's code as a *model from code* (:mod:`forcelang.mlflow_model_code`, no pickled Python object).

Its MLmodel names no path of the machine that logged it (:class:`_PortablePyfunc`), and its requirements pin
versions PyPI holds (:func:`requirements`).

``predict`` takes a DataFrame of one of two kinds (the signature declares both, every column optional):

- a ``text`` column: phrase -> force, mapped as the recorded ``translate.method`` says (:mod:`forcelang.mapping`).
  One row per text: ``text``, the mapped MVV ``phrase`` (its sentence, empty for text that is not a command),
  ``modifier``, ``direction``, ``confidence`` in [0, 1], ``method``, ``t`` (steps,) s and ``force`` (steps x 3: fx,
  fy, fz in N);
- ``t, fx, fy, fz`` samples (s, N), optionally with a ``recording`` column naming which recording each sample belongs
  to (one recording without it): force -> phrase. One row per recording, in order of first appearance:
  ``recording``, ``phrase``, ``modifier``, ``direction``. Each recording is scaled by its own statistic, as
  ``forcelang describe`` scales one ``t,fx,fy,fz`` file.

Anything else (both kinds, neither, a text the mapping refuses, a recording too short or without force) is an
``MlflowException`` with
``INVALID_PARAMETER_VALUE``, which ``mlflow models serve`` answers with HTTP 400 and the message.

The encoder for ``text`` input: by default (``reference``) the model records ``embed.sbert_model`` and resolves it
when first asked to map a text with ``translate.method: nearest_phrase`` (``compose`` needs no encoder), exactly as
``forcelang translate`` does (:func:`forcelang.sbert.resolve_model_dir`:
the packaged MiniLM, ``.sbert/`` of the working directory or of the forcelang checkout, a local folder, the local
Hugging Face cache), so versions do not carry 420 MB of mpnet each; force -> phrase never needs it. ``bundle`` copies
the encoder folder into the model, for a machine that has forcelang but not the encoder.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Mapping

import mlflow.pyfunc
import numpy as np
import pandas as pd

from forcelang import io

if TYPE_CHECKING:
    from forcelang.translate import ForceLanguage

SETTINGS_FILE = "forcelang.json"
CODE_FILE = Path(__file__).with_name("mlflow_model_code.py")
REGISTERED_PREFIX = "forcelang-"
DIGEST_TAG = "forcelang.model_digest"  # on a model version: the files and settings it was made from
ENCODERS = ("reference", "bundle")
TEXT_COLUMN, RECORDING_COLUMN = "text", "recording"
SAMPLE_COLUMNS = ("t", "fx", "fy", "fz")
#: What a logged model lists as its requirements (``mlflow models serve --env-manager local`` uses this
#: environment; the list says what the model was made with). forcelang itself must be installed.
REQUIREMENTS = ("forcelang", "mlflow", "numpy", "pandas", "scipy", "torch", "safetensors", "scikit-learn", "skops",
                "sentence-transformers")
#: The params a served translator reads (``ForceLanguage``): preprocessing of recordings, the open-vocabulary
#: mapping and force derivation, the encoder; stored with the model and tagged on its version.
SERVED_PARAMS = ("preprocess", "translate", "embed")


def registered_name(model: str) -> str:
    """The registry name of model ``model``: ``forcelang-DAE_S``."""
    return f"{REGISTERED_PREFIX}{model}"


# ------------------------------------------------------------------------------------------------ the model


class TranslatorModel(mlflow.pyfunc.PythonModel):
    """The pyfunc model wrapping one :class:`ForceLanguage` (:mod:`forcelang.mlflow_model_code` makes it)."""

    language: "ForceLanguage"

    def load_context(self, context: Any) -> None:
        from forcelang.models import load_model
        from forcelang.translate import ForceLanguage

        settings = io.read_json(context.artifacts["settings"])
        params = dict(settings["params"])
        if "encoder" in context.artifacts:  # bundled: the folder inside the model, whatever params named
            params["embed"] = {**params["embed"], "sbert_model": context.artifacts["encoder"]}
        self.language = ForceLanguage(translator=load_model(context.artifacts["translator"]), params=params,
                                      reference_scale=float(settings["reference_scale"]))

    def predict(self, context: Any, model_input: pd.DataFrame, params: dict[str, Any] | None = None) -> pd.DataFrame:
        return predict(self.language, pd.DataFrame(model_input))


def _invalid(message: str) -> Exception:
    from mlflow.exceptions import MlflowException
    from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE

    return MlflowException(message, error_code=INVALID_PARAMETER_VALUE)


def predict(language: "ForceLanguage", frame: pd.DataFrame) -> pd.DataFrame:
    """The served answer to ``frame`` (module docstring): phrase -> force for a ``text`` column, force -> phrase for
    ``t, fx, fy, fz`` samples."""
    columns = [c for c in frame.columns if frame[c].notna().any()]  # the signature fills absent columns with None
    has_text, samples = TEXT_COLUMN in columns, [c for c in SAMPLE_COLUMNS if c in columns]
    if has_text and samples:
        raise _invalid(f"expected either a {TEXT_COLUMN!r} column (phrase -> force) or {', '.join(SAMPLE_COLUMNS)} "
                       f"samples (force -> phrase), got both: {columns}")
    if has_text:
        return _translate(language, frame[TEXT_COLUMN])
    if len(samples) == len(SAMPLE_COLUMNS):
        return _describe(language, frame)
    raise _invalid(f"expected a {TEXT_COLUMN!r} column (phrase -> force) or the columns {', '.join(SAMPLE_COLUMNS)} "
                   f"with an optional {RECORDING_COLUMN!r} (force -> phrase), got "
                   f"{columns or 'none of them (columns the signature does not name are dropped)'}")


def _translate(language: "ForceLanguage", texts: pd.Series) -> pd.DataFrame:
    if texts.isna().any():
        raise _invalid(f"{TEXT_COLUMN!r}: row(s) {np.flatnonzero(texts.isna().to_numpy()).tolist()} hold no text")
    from forcelang.commands import CommandRefused

    results = language.translate_each([str(t) for t in texts])
    refused = [f"text {i} {r}" for i, r in enumerate(results) if isinstance(r, CommandRefused)]
    if refused:
        raise _invalid("; ".join(refused))
    return pd.DataFrame({
        TEXT_COLUMN: [r.text for r in results],
        "phrase": [r.phrase_text for r in results],
        "modifier": [r.phrase[0] for r in results],
        "direction": [r.phrase[1] for r in results],
        "confidence": [float(r.confidence) for r in results],
        "method": [r.method for r in results],
        "t": [r.t.tolist() for r in results],
        "force": [r.force.tolist() for r in results],
    })


def _describe(language: "ForceLanguage", frame: pd.DataFrame) -> pd.DataFrame:
    if RECORDING_COLUMN in frame and frame[RECORDING_COLUMN].notna().any():
        keys = frame[RECORDING_COLUMN].astype(str)
    else:
        keys = pd.Series(["0"] * len(frame), index=frame.index)
    names, phrases, problems = [], [], []
    for name, samples in frame.groupby(keys, sort=False):
        values = samples[list(SAMPLE_COLUMNS)].apply(pd.to_numeric, errors="coerce").to_numpy(dtype=float)
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        try:
            if bad.size:
                raise ValueError(f"row(s) {samples.index[bad].tolist()} hold a missing or non-numeric sample")
            phrase = language.describe(values[:, 0], values[:, 1:])
        except ValueError as err:
            problems.append(f"recording {name!r}: {err}")
            continue
        names.append(str(name))
        phrases.append(phrase)
    if problems:
        raise _invalid("; ".join(problems))
    from forcelang.vocab import phrase_label

    return pd.DataFrame({RECORDING_COLUMN: names, "phrase": [phrase_label(*p) for p in phrases],
                         "modifier": [p[0] for p in phrases], "direction": [p[1] for p in phrases]})


# ------------------------------------------------------------------------------------------------ logging


def signature() -> Any:
    """Inputs: ``text`` or ``recording, t, fx, fy, fz`` (every column optional); outputs: both answers' columns."""
    from mlflow.models import ModelSignature
    from mlflow.types.schema import AnyType, Array, ColSpec, Schema

    inputs = Schema([ColSpec("string", TEXT_COLUMN, required=False),
                     ColSpec(AnyType(), RECORDING_COLUMN, required=False),
                     *(ColSpec("double", c, required=False) for c in SAMPLE_COLUMNS)])
    outputs = Schema([ColSpec("string", TEXT_COLUMN, required=False),
                      ColSpec(AnyType(), RECORDING_COLUMN, required=False),
                      ColSpec("string", "phrase"), ColSpec("string", "modifier"), ColSpec("string", "direction"),
                      ColSpec("double", "confidence", required=False), ColSpec("string", "method", required=False),
                      ColSpec(Array("double"), "t", required=False),
                      ColSpec(Array(Array("double")), "force", required=False)])
    return ModelSignature(inputs=inputs, outputs=outputs)


def input_example() -> pd.DataFrame:
    return pd.DataFrame({TEXT_COLUMN: ["move gently forward"]})


def requirements() -> list[str]:
    """``name==version`` of :data:`REQUIREMENTS` as installed here, each version without its local label
    (``torch==2.13.0``, not ``2.13.0+cpu``): a local label names a build of one index (PyTorch's CPU wheels), which
    PyPI does not hold, so ``mlflow models serve --env-manager virtualenv`` could not install the pin."""
    pins = []
    for dist in REQUIREMENTS:
        try:
            version = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
        pins.append(f"{dist}=={version.split('+', 1)[0]}")
    return pins


def served_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """The sections of ``params`` a served translator reads (:data:`SERVED_PARAMS`)."""
    return {key: params[key] for key in SERVED_PARAMS}


def folder_digest(folder: Path, settings: Mapping[str, Any]) -> str:
    """SHA-256 over the model folder's files (names and bytes) and its settings: equal for a retrain that produced the
    same model, so the registry gets no new version for it."""
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode())
    for file in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(file.relative_to(folder).as_posix().encode() + b"\0" + io.file_sha256(file).encode())
    return digest.hexdigest()


def log_translator(mlflow: Any, *, run_id: str, model: str, folder: Path, params: Mapping[str, Any],
                   reference_scale: float, encoder: str = "reference", register: bool = True,
                   version_tags: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Log the model in ``folder`` (the train stage's output) on run ``run_id`` as an MLflow pyfunc model named
    ``model`` and, with ``register``, register it as ``forcelang-<model>`` unless its newest version already holds the
    same files and settings (:func:`folder_digest`). ``version_tags`` (data fingerprint, participants, git commit)
    go on a new version with the params and the digest. Returns ``{"model_uri", "version"}`` (version None when not
    registered, the existing one's number when the model was already there)."""
    import tempfile

    from forcelang import sbert
    from forcelang.mapping import method_of

    if encoder not in ENCODERS:
        raise ValueError(f"params.yaml mlflow_models.encoder must be one of {ENCODERS}, got {encoder!r}")
    settings = {"model": model, "params": served_params(params), "reference_scale": float(reference_scale),
                "encoder": sbert.model_id(str(params["embed"]["sbert_model"])), "encoder_bundled": encoder == "bundle"}
    digest = folder_digest(folder, settings)
    with tempfile.TemporaryDirectory() as tmp:
        settings_file = Path(tmp) / SETTINGS_FILE
        io.write_json(settings_file, {**settings, "digest": digest})
        artifacts = {"translator": str(folder), "settings": str(settings_file)}
        if encoder == "bundle":
            artifacts["encoder"] = str(sbert.resolve_model_dir(str(params["embed"]["sbert_model"])))
        active = mlflow.active_run()
        if active is None or active.info.run_id != run_id:  # log_model logs to the active run: the stage's
            raise RuntimeError(f"log_translator: run {run_id} must be the active run")
        info = _log_model(mlflow, name=model, python_model=str(CODE_FILE), artifacts=artifacts,
                          signature=signature(), input_example=input_example(), pip_requirements=requirements(),
                          metadata={"forcelang_model": model, "digest": digest,
                                    "translate_method": method_of(params["translate"])},
                          tags=_source_tag())
    if not register:
        return {"model_uri": info.model_uri, "version": None}
    name = registered_name(model)
    client = mlflow.MlflowClient()
    newest = _newest_version(client, name)
    if newest is not None and newest.tags.get(DIGEST_TAG) == digest:
        return {"model_uri": info.model_uri, "version": int(newest.version), "new": False}
    tags = {**(version_tags or {}), DIGEST_TAG: digest,
            "params": json.dumps(served_params(params) | {model: params[model], "train": params["train"]},
                                 sort_keys=True, default=str)}
    version = mlflow.register_model(info.model_uri, name, tags=tags)
    return {"model_uri": info.model_uri, "version": int(version.version), "new": True}


def _log_model(mlflow: Any, **kwargs: Any) -> Any:
    """``mlflow.pyfunc.log_model`` (the same ``Model.log`` call) with :class:`_PortablePyfunc` as the flavor, and
    without writing bytecode: validating the input example imports the code file from the model's own folder, which
    would leave a ``__pycache__/`` in the logged model."""
    import sys

    from mlflow.models import Model

    before, sys.dont_write_bytecode = sys.dont_write_bytecode, True
    try:
        return Model.log(artifact_path=None, flavor=_PortablePyfunc, flavor_name="pyfunc.ModelFromCode", **kwargs)
    finally:
        sys.dont_write_bytecode = before


class _PortablePyfunc:
    """``mlflow.pyfunc`` as a flavor for ``Model.log`` whose MLmodel names no path of the machine that logged it.

    ``mlflow.pyfunc.save_model`` records the code file as ``Path(python_model).resolve()`` (``model_code_path``) and
    each artifact's source as given (``artifacts.<name>.uri``: the model folder, a temporary settings file, the
    encoder folder). Loading reads neither: MLflow's model-from-code loader joins the model's own folder with the
    *file name* of ``model_code_path``, and each artifact with its ``path`` inside the model. So the MLmodel records
    the file name and, as each artifact's ``uri``, its path inside the model; ``Model.log`` then loads the model
    from these files to validate the input example, before anything is uploaded."""

    @staticmethod
    def save_model(path: str, mlflow_model: Any, **kwargs: Any) -> None:
        from mlflow.models.model import MLMODEL_FILE_NAME, MODEL_CODE_PATH

        mlflow.pyfunc.save_model(path=path, mlflow_model=mlflow_model, **kwargs)
        flavor = mlflow_model.flavors[mlflow.pyfunc.FLAVOR_NAME]
        flavor[MODEL_CODE_PATH] = os.path.basename(flavor[MODEL_CODE_PATH])
        for artifact in (flavor.get("artifacts") or {}).values():
            artifact["uri"] = artifact["path"]
        mlflow_model.save(os.path.join(path, MLMODEL_FILE_NAME))


def _newest_version(client: Any, name: str) -> Any:
    from mlflow.exceptions import MlflowException

    try:
        versions = client.search_model_versions(f"name = '{name}'", order_by=["version_number DESC"], max_results=1)
    except MlflowException:
        return None
    return versions[0] if versions else None


def _source_tag() -> dict[str, str]:
    """``mlflow.source.name`` for a logged model: the script that runs (``stages/train.py``) relative to the working
    directory (a stage's project root) when it lies inside, else its file name. MLflow's own value is the absolute
    path, which names the machine's folders in the store."""
    import sys

    script = Path(sys.argv[0]) if sys.argv and sys.argv[0] else None
    if script is None or not script.is_file():
        return {}
    try:
        name = script.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        name = script.name
    return {"mlflow.source.name": name}


# ------------------------------------------------------------------------------------------------ loading


def load_language(uri: str, *, tracking_uri: str | None = None) -> "ForceLanguage":
    """The :class:`ForceLanguage` of the logged or registered model ``uri`` (``models:/forcelang-DAE_S/latest``,
    ``models:/forcelang-DAE_S@champion``, ``runs:/<run>/DAE_S``), from the store ``tracking_uri`` (default: MLflow's
    own resolution, ``MLFLOW_TRACKING_URI``); the process's MLflow URIs are as before afterwards."""
    with _store(tracking_uri):
        loaded = mlflow.pyfunc.load_model(uri)
    wrapped = loaded.unwrap_python_model()
    if not isinstance(wrapped, TranslatorModel):
        raise ValueError(f"{uri}: not a forcelang translator (its python model is {type(wrapped).__name__})")
    return wrapped.language


@contextlib.contextmanager
def _store(uri: str | None) -> Iterator[None]:
    """Resolve ``models:/`` and ``runs:/`` URIs against store ``uri`` meanwhile. MLflow keeps its tracking and
    registry URIs in module globals and environment variables, so both are put back afterwards (a library call must
    not point later MLflow calls of its caller at another store)."""
    if not uri:
        yield
        return
    from mlflow.tracking._model_registry import utils as registry
    from mlflow.tracking._tracking_service import utils as tracking

    names = ("MLFLOW_TRACKING_URI", "MLFLOW_REGISTRY_URI")
    env, saved = {n: os.environ.get(n) for n in names}, (tracking._tracking_uri, registry._registry_uri)
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)
    try:
        yield
    finally:
        mlflow.set_tracking_uri(saved[0])
        registry._registry_uri = saved[1]
        for name, value in env.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value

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

Registration (:func:`log_translator`): identical files and settings map to one version of ``forcelang-<MODEL>``;
each new version is tagged with the params that made it and their key (``forcelang.config_key``), the DVC
experiment that registered it (``dvc.exp_name``) and a one-line description. Alias ``@paper`` names the version of
the faithful default on the shipped data, the one a plain pipeline run registers from the committed params
(:func:`paper_check`); ``/latest`` is whichever version was registered last, an experiment's included.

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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Mapping

# MLflow draws a "Downloading artifacts" bar for every download of a few small files: logging a model (log_model
# loads it back to check the input example) and loading one (runs:/ and remote URIs). Those bars are noise in the
# train stages' logs and in translate / describe output, so they are off unless the user's environment turns them on.
# Set before mlflow is imported, and here because every logging and loading of a translator goes through this module.
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

import mlflow.pyfunc  # noqa: E402
import numpy as np
import pandas as pd

from forcelang import io

if TYPE_CHECKING:
    from forcelang.translate import ForceLanguage

SETTINGS_FILE = "forcelang.json"
CODE_FILE = Path(__file__).with_name("mlflow_model_code.py")
REGISTERED_PREFIX = "forcelang-"
DIGEST_TAG = "forcelang.model_digest"  # on a model version: the files and settings it was made from
CONFIG_KEY_TAG = "forcelang.config_key"  # on a model version: <MODEL>-<12 hex> of the params that made it
EXP_TAG = "dvc.exp_name"  # on a model version registered by a DVC experiment: its name (absent for a pipeline run)
#: The alias of the version a plain pipeline run registers from the committed params on the shipped data
#: (:func:`paper_check`): ``models:/forcelang-<MODEL>@paper``, what ``make serve`` serves by default.
PAPER_ALIAS = "paper"
PAPER_RAW_DIR = "data/raw"  # the shipped digitized participants, params.yaml's data.raw_dir as committed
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
#: Beside the model's own section, the params sections that make a registered version (:func:`config_params`).
CONFIG_SECTIONS = ("binary", "train", "data", *SERVED_PARAMS)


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


def config_params(params: Mapping[str, Any], model: str) -> dict[str, Any]:
    """The params that make model ``model``: its own section and its entry under ``models`` (the architecture),
    ``binary``, ``train``, ``data`` (which trials it is fitted on) and the :data:`SERVED_PARAMS` it translates with.
    Sections ``params`` lacks are left out (a params.yaml of another commit may not declare the model)."""
    entries = {encoding: {model: declared[model]} for encoding, declared in (params.get("models") or {}).items()
               if isinstance(declared, Mapping) and model in declared}
    config = {key: params[key] for key in (model, *CONFIG_SECTIONS) if key in params}
    return config | ({"models": entries} if entries else {})


def config_json(params: Mapping[str, Any], model: str) -> str:
    """:func:`config_params` as canonical JSON: the version's ``params`` tag, the text :func:`config_key` hashes."""
    return json.dumps(config_params(params, model), sort_keys=True, default=str)


def config_key(params: Mapping[str, Any], model: str) -> str:
    """``<model>-<12 hex>``: the model's name and the first 12 hex digits of the SHA-256 of :func:`config_json`, so
    the versions made with the same params share a key and the UI's version list tells the others apart."""
    return f"{model}-{hashlib.sha256(config_json(params, model).encode()).hexdigest()[:12]}"


@dataclass(frozen=True)
class Origin:
    """Where a registration comes from, which decides whether its version becomes ``@paper`` (:func:`paper_check`).

    ``exp_name``: the DVC experiment that ran the stage (``DVC_EXP_NAME``), None for a plain pipeline run;
    ``committed_params``: ``params.yaml`` as committed at git HEAD, None where there is none (no git repository, no
    commit, no such file); ``data_committed``: whether ``data.raw_dir`` holds exactly the files committed at HEAD.
    The defaults describe an origin nothing is known of, which never moves ``@paper``."""

    exp_name: str | None = None
    committed_params: Mapping[str, Any] | None = None
    data_committed: bool = False


def paper_check(params: Mapping[str, Any], model: str, origin: Origin) -> str | None:
    """None when the version the run registers is the project's faithful default on its shipped data, the one
    ``@paper`` names; else why it is not, as the version's description says it. The rule:

    1. the run is not a DVC experiment (``origin.exp_name`` unset or empty): experiments are trials beside the
       faithful run (``make repro-quick``, ``dvc exp run -S ...``);
    2. ``data.raw_dir`` is :data:`PAPER_RAW_DIR`, the shipped digitized participants, and that folder holds its
       committed files (no participant added, edited or removed);
    3. the params that make the model (:func:`config_params`) equal those of ``params.yaml`` as committed at git
       HEAD: an uncommitted edit of params.yaml followed by ``dvc repro`` is a trial too.
    """
    raw_dir = str((params.get("data") or {}).get("raw_dir", ""))
    if origin.exp_name:
        return f"DVC experiment {origin.exp_name}"
    if os.path.normpath(raw_dir) != PAPER_RAW_DIR:
        return f"pipeline run on {raw_dir}"
    if not origin.data_committed:
        return f"pipeline run on {PAPER_RAW_DIR} with uncommitted changes there"
    if origin.committed_params is None:
        return f"pipeline run on {PAPER_RAW_DIR}, no params.yaml committed at git HEAD to compare with"
    ours, committed = config_params(params, model), config_params(origin.committed_params, model)
    if ours != committed:
        differ = sorted(k for k in ours.keys() | committed.keys() if ours.get(k) != committed.get(k))
        return f"pipeline run on {PAPER_RAW_DIR}, params differ from params.yaml at git HEAD in {', '.join(differ)}"
    return None


def version_description(model: str, reason: str | None) -> str:
    """The one line a new version's description holds: what made it (``reason`` from :func:`paper_check`)."""
    return f"{model}, {reason or f'pipeline run on {PAPER_RAW_DIR} with the committed params (the faithful default)'}"


def log_translator(mlflow: Any, *, run_id: str, model: str, folder: Path, params: Mapping[str, Any],
                   reference_scale: float, encoder: str = "reference", register: bool = True,
                   version_tags: Mapping[str, str] | None = None, origin: Origin = Origin()) -> dict[str, Any]:
    """Log the model in ``folder`` (the train stage's output) on run ``run_id`` as an MLflow pyfunc model named
    ``model`` and, with ``register``, register it as ``forcelang-<model>``.

    A version of that name holding the same files and settings (:func:`folder_digest`), whichever its number, is
    reused: identical fits map to one version. Otherwise a new version gets ``version_tags`` (data fingerprint,
    participants, git commit), the params (:func:`config_json`), :func:`config_key`, the digest, ``dvc.exp_name``
    for a DVC experiment, and a one-line description (:func:`version_description`). When :func:`paper_check`
    passes for ``origin``, alias ``@paper`` moves to the version, new or reused; an experiment's registration never
    moves it. Returns ``{"model_uri", "version", "new", "alias"}`` (version None when not registered; alias
    ``"paper"`` when ``@paper`` names the version now, else None)."""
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
        return {"model_uri": info.model_uri, "version": None, "new": False, "alias": None}
    name = registered_name(model)
    client = mlflow.MlflowClient(tracking_uri=mlflow.get_tracking_uri(), registry_uri=mlflow.get_registry_uri())
    reason = paper_check(params, model, origin)
    found = _version_with_digest(client, name, digest)
    if found is None:
        tags = {**(version_tags or {}), DIGEST_TAG: digest, CONFIG_KEY_TAG: config_key(params, model),
                "params": config_json(params, model), **({EXP_TAG: origin.exp_name} if origin.exp_name else {})}
        version = str(mlflow.register_model(info.model_uri, name, tags=tags).version)
        client.update_model_version(name, version, description=version_description(model, reason))
    else:
        version = str(found.version)
    if reason is None:
        client.set_registered_model_alias(name, PAPER_ALIAS, version)
    alias = PAPER_ALIAS if _alias_version(client, name, PAPER_ALIAS) == version else None
    return {"model_uri": info.model_uri, "version": int(version), "new": found is None, "alias": alias}


#: Whether ``log_model`` loads the logged model and predicts its input example, as MLflow does by default. Off: it
#: would cost every train stage a model load and MLflow's scoring-server imports for a check that the model's code,
#: not the fit, passes or fails; tests/test_mlflow_model.py serves the logged model and checks both kinds of input.
VALIDATE_EXAMPLE = False


def _log_model(mlflow: Any, **kwargs: Any) -> Any:
    """``mlflow.pyfunc.log_model`` (the same ``Model.log`` call) with :class:`_PortablePyfunc` as the flavor, and
    without writing bytecode: validating the input example imports the code file from the model's own folder, which
    would leave a ``__pycache__/`` in the logged model."""
    import sys

    from mlflow.models import Model

    before, sys.dont_write_bytecode = sys.dont_write_bytecode, True
    try:
        return Model.log(artifact_path=None, flavor=_PortablePyfunc, flavor_name="pyfunc.ModelFromCode",
                         validate_serving_input=VALIDATE_EXAMPLE, **kwargs)
    finally:
        sys.dont_write_bytecode = before


class _PortablePyfunc:
    """``mlflow.pyfunc`` as a flavor for ``Model.log`` whose MLmodel names no path of the machine that logged it.

    ``mlflow.pyfunc.save_model`` records the code file as ``Path(python_model).resolve()`` (``model_code_path``) and
    each artifact's source as given (``artifacts.<name>.uri``: the model folder, a temporary settings file, the
    encoder folder). Loading reads neither: MLflow's model-from-code loader joins the model's own folder with the
    *file name* of ``model_code_path``, and each artifact with its ``path`` inside the model. So the MLmodel records
    the file name and, as each artifact's ``uri``, its path inside the model, before anything is uploaded."""

    @staticmethod
    def save_model(path: str, mlflow_model: Any, **kwargs: Any) -> None:
        from mlflow.models.model import MLMODEL_FILE_NAME, MODEL_CODE_PATH

        kwargs.pop("validate_serving_input", None)  # Model.log's own option, not pyfunc.save_model's
        mlflow.pyfunc.save_model(path=path, mlflow_model=mlflow_model, **kwargs)
        flavor = mlflow_model.flavors[mlflow.pyfunc.FLAVOR_NAME]
        flavor[MODEL_CODE_PATH] = os.path.basename(flavor[MODEL_CODE_PATH])
        for artifact in (flavor.get("artifacts") or {}).values():
            artifact["uri"] = artifact["path"]
        mlflow_model.save(os.path.join(path, MLMODEL_FILE_NAME))


def _version_with_digest(client: Any, name: str, digest: str) -> Any:
    """The version of registered model ``name`` tagged with ``digest`` (:data:`DIGEST_TAG`), among all its versions:
    the one ``@paper`` names if it is one of them, else the oldest; None when there is none or no model ``name``."""
    from mlflow.exceptions import MlflowException

    try:
        versions = client.search_model_versions(f"name = '{name}' AND tags.`{DIGEST_TAG}` = '{digest}'")
    except MlflowException:
        return None
    if not versions:
        return None
    paper = _alias_version(client, name, PAPER_ALIAS)
    return next((v for v in versions if str(v.version) == paper), min(versions, key=lambda v: int(v.version)))


def _alias_version(client: Any, name: str, alias: str) -> str | None:
    """The version ``name@alias`` names, None when the alias is not set."""
    from mlflow.exceptions import MlflowException

    try:
        return str(client.get_model_version_by_alias(name, alias).version)
    except MlflowException:
        return None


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
    """The :class:`ForceLanguage` of the logged or registered model ``uri`` (``models:/forcelang-DAE_S@paper``,
    ``models:/forcelang-DAE_S/latest``, ``models:/forcelang-DAE_S/3``, ``runs:/<run>/DAE_S``), from the store
    ``tracking_uri`` (default: MLflow's own resolution, ``MLFLOW_TRACKING_URI``); the process's MLflow URIs are as
    before afterwards. A SQLite store recorded in another folder (a moved or copied project) is re-rooted first
    (:func:`forcelang.tracking_store.follow_move_or_warn`)."""
    from forcelang.tracking_store import follow_move_or_warn

    store = tracking_uri or mlflow.get_tracking_uri()
    if store.startswith("sqlite:///"):
        follow_move_or_warn(store.removeprefix("sqlite:///").split("?")[0])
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

"""MLflow tracking of pipeline stages: one parent run per ``dvc repro``, one nested run per stage that executed.

Where it sits: every stage in ``stages/`` wraps its work in ``stage_run(...)``; nothing in the pipeline reads MLflow
back, so tracking can be off or broken without touching a DVC output.

Stages call::

    with stage_run("ingest", params, keys=["data"]) as run:
        run.log_metrics({"n_trials": 420})                      # step=None: a summary, also shown on the parent
        run.log_artifact("reports/ingest_issues.csv")
        with run.nested("in_distribution/DAE_B", params={...}) as child:
            child.log_metrics({"PhraseSim": 0.7}, step=split_index)           # one point per split
            child.log_metrics({"in_distribution.DAE_B.PhraseSim": 0.68})      # the setting mean, SPEC name

A per-split series and its summary need different names: MLflow shows a run's value at its highest step.

Store: ``MLFLOW_TRACKING_URI`` when set (a team server), else ``sqlite:///<repo>/mlflow.db`` with artifacts in
``<repo>/mlartifacts/``, where <repo> is the project repository even when DVC runs the stage in a temporary
experiment folder (``dvc exp run --temp/--queue``).

Grouping: DVC runs each stage in its own process, one after the other. The stages of one invocation recognise
each other by their ancestor ``dvc`` process (host, pid, start time, plus ``DVC_EXP_NAME``), stored in the
``forcelang.invocation`` tag of the parent run, so nothing outside MLflow holds state a crash could leave behind.
The parent is marked FINISHED at the end of each stage and set back to RUNNING by the next stage of the same
invocation; once FAILED or KILLED it stays so. A stage run on its own forms its own invocation.

Errors: any failure of the store prints one message to stderr and turns the remaining calls into no-ops
(``tracking.on_error: warn``), or raises ``TrackingError`` once the stage's body has completed (``fail``). The
stage's own exceptions always pass through unchanged; only the process that opened a run logs to it.
mlflow is imported only when tracking is on, at the first call that needs it.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, TypeVar

if TYPE_CHECKING:
    from mlflow.tracking import MlflowClient

INVOCATION_TAG = "forcelang.invocation"
KIND_TAG = "forcelang.kind"  # pipeline | stage | nested
PARENT_TAG = "mlflow.parentRunId"
STORE_FILE = "mlflow.db"
ARTIFACTS_DIR = "mlartifacts"
# Fail fast against an unreachable server instead of MLflow's default 7 retries with backoff and 120 s timeouts;
# setdefault, so a user's own values win.
HTTP_ENV_DEFAULTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "15"}
SQLITE_TIMEOUT_S = 30  # sqlite3 busy timeout of the default store (MLflow adds its own 20 s per session)
_MAX_VALUE_CHARS = 5000  # below MLflow's limits on param (6000) and tag (8000) values

T = TypeVar("T")


class TrackingError(RuntimeError):
    """The tracking store failed and ``tracking.on_error`` is ``fail``."""


@dataclass(frozen=True, kw_only=True)
class TrackingConfig:
    """The ``tracking:`` section of params.yaml."""

    enabled: bool = True
    experiment: str = "forcelang"
    on_error: str = "warn"

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "TrackingConfig":
        section = params.get("tracking") or {}
        unknown = sorted(set(section) - {"enabled", "experiment", "on_error"})
        if unknown:
            raise ValueError(f"params.yaml tracking: unknown keys {unknown}; expected enabled, experiment, on_error")
        config = cls(
            enabled=bool(section.get("enabled", True)),
            experiment=str(section.get("experiment", "forcelang")),
            on_error=str(section.get("on_error", "warn")),
        )
        if config.on_error not in ("warn", "fail"):
            raise ValueError(f"params.yaml tracking.on_error: expected 'warn' or 'fail', got {config.on_error!r}")
        return config


# ---- where the store is ----


def repo_root(start: Path | None = None) -> Path:
    """The project repository, as an absolute path.

    ``DVC_ROOT`` first: DVC sets it for every stage command, and for ``dvc exp run --temp/--queue`` it points at the
    original repository rather than the temporary copy. Otherwise the nearest folder at or above ``start`` (default:
    the working directory) holding ``dvc.yaml`` or ``.dvc``. A path inside ``.dvc/tmp/exps/`` resolves to the
    repository holding that folder.
    """
    env_root = os.environ.get("DVC_ROOT")
    root = Path(env_root) if env_root else _nearest_dvc_folder((start or Path.cwd()).resolve())
    parts = root.resolve().parts
    for i in range(len(parts) - 2):
        if parts[i : i + 3] == (".dvc", "tmp", "exps"):
            return Path(*parts[:i])
    return Path(*parts)


def _nearest_dvc_folder(start: Path) -> Path:
    for folder in (start, *start.parents):
        if (folder / "dvc.yaml").is_file() or (folder / ".dvc").is_dir():
            return folder
    return start


def default_tracking_uri(root: Path | None = None) -> str:
    """``sqlite:///<repo>/mlflow.db`` with a busy timeout, so a reader (the UI) never makes a stage hit a lock."""
    return f"sqlite:///{(root or repo_root()) / STORE_FILE}?timeout={SQLITE_TIMEOUT_S}"


def tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` when set, else the project's SQLite store."""
    return os.environ.get("MLFLOW_TRACKING_URI") or default_tracking_uri()


def artifact_location(uri: str, experiment: str) -> str | None:
    """For a SQLite store: ``<folder of the .db>/mlartifacts/<experiment>`` as a file URI; else the server decides."""
    if not uri.startswith("sqlite:///"):
        return None
    db_path = Path(uri.removeprefix("sqlite:///").split("?", 1)[0])
    safe_name = re.sub(r"[^A-Za-z0-9._-]", "_", experiment)
    return (db_path.parent / ARTIFACTS_DIR / safe_name).as_uri()


# ---- who is running: invocation, code, data ----


def invocation_key() -> str:
    """Identity of the ``dvc`` command this process runs under (this process itself when there is none)."""
    import psutil

    owner = psutil.Process()
    for ancestor in owner.parents():
        try:
            if _is_dvc_command(ancestor.cmdline()):
                owner = ancestor
                break
        except psutil.Error:
            continue
    key = f"{socket.gethostname()}:{owner.pid}-{int(owner.create_time() * 1000)}"
    # A queue worker may run several experiments in one process; each is its own pipeline run.
    exp_name = os.environ.get("DVC_EXP_NAME")
    key = f"{key}-{exp_name}" if exp_name else key
    return re.sub(r"[^A-Za-z0-9:._-]", "_", key)


def _is_dvc_command(cmdline: list[str]) -> bool:
    if not cmdline:
        return False
    program = Path(cmdline[0]).name
    if program in ("dvc", "dvc.exe"):
        return True
    if program.startswith("python") and len(cmdline) > 1:
        return Path(cmdline[1]).name == "dvc" or cmdline[1:3] == ["-m", "dvc"]
    return False


@lru_cache(maxsize=4)
def _git_tags(cwd: Path) -> dict[str, str]:
    """Commit and dirty state of the code that runs (the temporary copy, for ``dvc exp run --temp``)."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=20, check=True)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip()

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {}
    status = git("status", "--porcelain")
    tags = {"git.commit": commit, "mlflow.source.git.commit": commit}
    if status is not None:
        tags["git.dirty"] = str(bool(status)).lower()
    return tags


def hash_folder(folder: Path) -> dict[str, Any]:
    """SHA-256 over the relative paths and contents of every file under ``folder``, and its sub-folder names."""
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0")
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
        digest.update(b"\0")
    return {"sha256": digest.hexdigest(), "participants": sorted(p.name for p in folder.iterdir() if p.is_dir())}


def _data_tags(params: Mapping[str, Any]) -> dict[str, str]:
    raw_dir = (params.get("data") or {}).get("raw_dir")
    if not raw_dir or not Path(raw_dir).is_dir():
        return {}
    try:
        from forcelang.rawdata import data_fingerprint
    except ImportError:  # the raw-data module is optional for tracking; the same content hash without it
        data_fingerprint = hash_folder
    fingerprint = data_fingerprint(Path(raw_dir))
    participants = [str(p) for p in fingerprint["participants"]]
    return {
        "data.fingerprint": str(fingerprint["sha256"]),
        "data.participants": ",".join(participants),
        "data.n_participants": str(len(participants)),
    }


def _context_tags(params: Mapping[str, Any]) -> dict[str, str]:
    """Tags every run of this process carries: code, DVC experiment, data and SBERT models."""
    tags = dict(_git_tags(Path.cwd().resolve()))
    for env, tag in (("DVC_EXP_NAME", "dvc.exp_name"), ("DVC_EXP_BASELINE_REV", "dvc.exp_baseline_rev")):
        if os.environ.get(env):
            tags[tag] = os.environ[env]
    for section, tag in (("embed", "sbert.embed_model"), ("metrics", "sbert.metrics_model")):
        model = (params.get(section) or {}).get("sbert_model")
        if model:
            tags[tag] = str(model)
    tags.update(_data_tags(params))
    return {k: _clip(v) for k, v in tags.items()}


# ---- params ----


def flatten_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """``{"DAE_B": {"latent_dim": 16}}`` -> ``{"DAE_B.latent_dim": "16"}``; lists stay one value."""
    flat: dict[str, str] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            flat.update(flatten_params(value, f"{name}."))
        else:
            flat[name] = _clip(value)
    return flat


def select_params(params: Mapping[str, Any], keys: list[str] | None) -> dict[str, str]:
    """The flattened params under ``keys`` (sections or dotted keys); all of them when ``keys`` is None."""
    if keys is None:
        return flatten_params(params)
    flat: dict[str, str] = {}
    for key in keys:
        value: Any = params
        for part in key.split("."):
            if not isinstance(value, Mapping) or part not in value:
                raise KeyError(f"params.yaml has no key {key!r} (asked for by the stage's tracking keys)")
            value = value[part]
        flat.update(flatten_params(value, f"{key}.") if isinstance(value, Mapping) else {key: _clip(value)})
    return flat


def metric_prefix(stage: str) -> str:
    """``train@DAE_B`` -> ``train.DAE_B.``: a stage's name as a valid MLflow metric-name prefix."""
    return re.sub(r"[^\w./ :-]", "_", stage.replace("@", ".")) + "."


def _clip(value: Any, limit: int = _MAX_VALUE_CHARS) -> str:
    text = str(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


# ---- runs ----


class _Session:
    """The store of one stage process: a lazily made client, and the first failure, after which nothing is sent."""

    def __init__(self, *, config: TrackingConfig, uri: str) -> None:
        self.config = config
        self.uri = uri
        self.error: Exception | None = None
        self._pid = os.getpid()
        self._client: MlflowClient | None = None
        self.experiment_id: str | None = None

    @property
    def active(self) -> bool:
        # Forked or spawned workers inherit handles but never log: only the stage's main process writes.
        return self.error is None and os.getpid() == self._pid

    def call(self, action: Callable[["MlflowClient"], T]) -> T | None:
        if not self.active:
            return None
        try:
            if self._client is None:
                self._client = self._connect()
            return action(self._client)
        except Exception as exc:  # whatever the store raises (HTTP, SQLAlchemy, MLflow), the stage goes on
            self._fail(exc)
            return None

    def _connect(self) -> "MlflowClient":
        from mlflow.exceptions import MlflowException
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri=self.uri)
        name = self.config.experiment
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            try:
                self.experiment_id = client.create_experiment(name, artifact_location=artifact_location(self.uri, name))
                return client
            except MlflowException:  # another invocation created it meanwhile
                experiment = client.get_experiment_by_name(name)
                if experiment is None:
                    raise
        if experiment.lifecycle_stage == "deleted":
            client.restore_experiment(experiment.experiment_id)
        self.experiment_id = experiment.experiment_id
        return client

    def _fail(self, exc: Exception) -> None:
        self.error = exc
        if self.config.on_error == "warn":
            print(f"forcelang.tracking: {self.describe_error()}; the stage's outputs are written but not logged "
                  "(tracking.on_error: warn)", file=sys.stderr)

    def describe_error(self) -> str:
        assert self.error is not None
        detail = _clip((str(self.error).strip().splitlines() or [""])[0], limit=240)
        uri = re.sub(r"//[^/@]+@", "//***@", self.uri)
        return f"MLflow tracking failed (store {uri}): {type(self.error).__name__}: {detail}"


class StageRun:
    """Handle of one MLflow run; every method is a no-op when tracking is off or the store has failed.

    Arguments are checked in every case (metric values must be numbers, artifacts must exist), so a stage that
    misuses the API fails the same way with tracking on or off.
    """

    def __init__(
        self,
        session: _Session | None = None,
        run_id: str | None = None,
        *,
        pipeline_id: str | None = None,
        stage_prefix: str = "",
        tags: Mapping[str, str] | None = None,
        params: Mapping[str, str] | None = None,
    ) -> None:
        self._session = session
        self._run_id = run_id
        self._pipeline_id = pipeline_id
        self._stage_prefix = stage_prefix
        self._tags = dict(tags or {})
        self._params = dict(params or {})

    @property
    def run_id(self) -> str | None:
        """The MLflow run id, or None when nothing is being logged."""
        return self._run_id if self._session is not None and self._session.active else None

    def _call(self, action: Callable[["MlflowClient"], Any]) -> None:
        if self._session is not None and self._run_id is not None:
            self._session.call(action)

    def log_params(self, params: Mapping[str, Any]) -> None:
        from_params = flatten_params(params)
        if from_params:
            self._call(lambda c: _log_batch(c, self._run_id, params=from_params))

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log ``metrics`` at ``step`` (MLflow step 0 when None).

        Summaries (``step=None``) are copied to the pipeline run, where the runs of every stage meet: dotted names
        (the SPEC's ``in_distribution.DAE_B.PhraseSim``) as they are, plain ones under the stage's name
        (``trials`` of ``train@DAE_B`` -> ``train.DAE_B.trials``), so that stages never overwrite each other there.
        """
        values = {str(k): float(v) for k, v in metrics.items()}
        if not values:
            return
        self._call(lambda c: _log_batch(c, self._run_id, metrics=values, step=int(step or 0)))
        if step is None and self._pipeline_id is not None:
            summary = {k if "." in k else f"{self._stage_prefix}{k}": v for k, v in values.items()}
            self._call(lambda c: _log_batch(c, self._pipeline_id, metrics=summary))

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        values = {str(k): _clip(v) for k, v in tags.items()}
        if values:
            self._call(lambda c: _log_batch(c, self._run_id, tags=values))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        if not Path(path).is_file():
            raise FileNotFoundError(f"tracking: artifact {path} is not a file")
        self._call(lambda c: c.log_artifact(self._run_id, str(path), artifact_path))

    def log_artifacts(self, folder: str | Path, artifact_path: str | None = None) -> None:
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"tracking: artifact folder {folder} is not a folder")
        self._call(lambda c: c.log_artifacts(self._run_id, str(folder), artifact_path))

    @contextlib.contextmanager
    def nested(self, name: str, params: Mapping[str, Any] | None = None) -> Iterator["StageRun"]:
        """A child run named ``name`` carrying this run's tags and params plus ``params``."""
        own = flatten_params(params or {})
        session = self._session
        if session is None or self._run_id is None or session.experiment_id is None:
            yield StageRun()
            return
        merged = {**self._params, **own}
        tags = {**self._tags, PARENT_TAG: self._run_id, KIND_TAG: "nested"}
        child_id = session.call(lambda c: _create_run(c, session.experiment_id, name, tags=tags, params=merged))
        child = StageRun(session, child_id, pipeline_id=self._pipeline_id, stage_prefix=self._stage_prefix,
                         tags=self._tags, params=merged)
        with _terminating(session, child_id):
            yield child


@contextlib.contextmanager
def stage_run(stage: str, params: Mapping[str, Any], *, keys: list[str] | None = None) -> Iterator[StageRun]:
    """Run ``stage`` under the pipeline's parent run; ``keys`` selects the params sections the stage reads.

    The run is named after the DVC stage (``DVC_STAGE``, e.g. ``evaluate_b@in_distribution-DAE_B``) or ``stage``.
    """
    config = TrackingConfig.from_params(params)
    stage_params = select_params(params, keys)
    if not config.enabled:
        yield StageRun()
        return
    for name, value in HTTP_ENV_DEFAULTS.items():
        os.environ.setdefault(name, value)
    session = _Session(config=config, uri=tracking_uri())
    # Inside the guard: a fingerprint that cannot be computed is a tracking failure, not a stage failure.
    run_name = os.environ.get("DVC_STAGE") or stage
    tags = {**(session.call(lambda c: _context_tags(params)) or {}), "dvc.stage": run_name}
    parent_id = session.call(lambda c: _open_parent(c, session.experiment_id, params, tags))
    run_id = None
    if parent_id is not None:
        stage_tags = {**tags, PARENT_TAG: parent_id, KIND_TAG: "stage"}
        run_id = session.call(lambda c: _create_run(c, session.experiment_id, run_name, tags=stage_tags,
                                                    params=stage_params))
    run = StageRun(session, run_id, pipeline_id=parent_id, stage_prefix=metric_prefix(run_name), tags=tags,
                   params=stage_params)
    with _terminating(session, run_id, parent_id=parent_id):
        yield run
    if session.error is not None and config.on_error == "fail":
        raise TrackingError(f"{session.describe_error()}; the stage's outputs are written "
                            "(tracking.on_error: fail)") from None  # the store's own traceback buries the point


@contextlib.contextmanager
def _terminating(session: _Session, run_id: str | None, *, parent_id: str | None = None) -> Iterator[None]:
    """End ``run_id`` (and refresh ``parent_id``) as FINISHED, FAILED, or KILLED on Ctrl-C; exceptions pass on."""
    status = "FAILED"
    try:
        yield
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    except SystemExit as exc:  # a stage's sys.exit(0) is a success
        status = "FINISHED" if exc.code in (0, None) else "FAILED"
        raise
    finally:
        if run_id is not None:
            session.call(lambda c: c.set_terminated(run_id, status=status))
        if parent_id is not None:
            session.call(lambda c: _close_parent(c, parent_id, status))


def _open_parent(client: "MlflowClient", experiment_id: str | None, params: Mapping[str, Any],
                 tags: Mapping[str, str]) -> str:
    """The parent run of this invocation, found by its tag or created with the whole params.yaml as params."""
    key = invocation_key()
    found = client.search_runs([experiment_id], filter_string=f"tags.`{INVOCATION_TAG}` = '{key}'", max_results=1)
    if found:
        parent = found[0]
        if parent.info.status not in ("FAILED", "KILLED"):
            client.update_run(parent.info.run_id, status="RUNNING")
        return parent.info.run_id
    parent_tags = {k: v for k, v in tags.items() if k != "dvc.stage"}
    parent_tags.update({INVOCATION_TAG: key, KIND_TAG: "pipeline"})
    name = os.environ.get("DVC_EXP_NAME") or f"pipeline {time.strftime('%Y-%m-%d %H:%M:%S')}"
    return _create_run(client, experiment_id, name, tags=parent_tags, params=flatten_params(params))


def _close_parent(client: "MlflowClient", parent_id: str, status: str) -> None:
    current = client.get_run(parent_id).info.status
    client.set_terminated(parent_id, status=current if current in ("FAILED", "KILLED") else status)


def _create_run(client: "MlflowClient", experiment_id: str | None, name: str, *, tags: Mapping[str, str],
                params: Mapping[str, str]) -> str:
    run_id = client.create_run(experiment_id, run_name=name, tags=dict(tags)).info.run_id
    if params:
        _log_batch(client, run_id, params=params)
    return run_id


def _log_batch(client: "MlflowClient", run_id: str | None, *, params: Mapping[str, str] | None = None,
               metrics: Mapping[str, float] | None = None, tags: Mapping[str, str] | None = None,
               step: int = 0) -> None:
    from mlflow.entities import Metric, Param, RunTag

    now = int(time.time() * 1000)
    client.log_batch(
        run_id,
        metrics=[Metric(k, v, now, step) for k, v in (metrics or {}).items()],
        params=[Param(k, v) for k, v in (params or {}).items()],
        tags=[RunTag(k, v) for k, v in (tags or {}).items()],
    )

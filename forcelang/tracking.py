"""MLflow tracking of pipeline stages: one parent run per reproduced configuration, one child run per stage.

Every stage wraps its work in ``stage_run``; nothing reads MLflow back, so tracking can be off or broken without
touching a DVC output::

    with stage_run("evaluate", params, keys=["DAE_B"]) as run:      # keys: the params sections the stage reads
        run.log_metrics({"trials": 420})                             # step=None: a summary, on the parent too
        with run.nested("in_distribution/DAE_B", params={...}) as child:
            child.log_metrics({"PhraseSim": 0.7}, step=split)        # a series; its summary needs another name

Grouping: DVC runs each stage in its own process, so a stage finds its pipeline run in the store by what is being
reproduced: a hash of the git commit MLflow records, the params, the raw-data fingerprint and ``DVC_EXP_NAME``,
kept in the parent's ``forcelang.config`` tag. A stage joins the newest parent with its key unless that parent
already holds a run of the same stage: then the configuration is reproduced once more (``dvc repro -f``, a rerun
after a failure or an uncommitted edit) and the stage starts a new parent, as a changed commit, param, data set
or experiment name does. No process inspection and no state file, so a crash cannot mislead the next run.
MLflow's ``start_run`` sets the ``mlflow.parentRunId`` and ``mlflow.source.*`` tags of every run.

Endings: a stage that returns ends FINISHED, one that raises FAILED, one stopped by SIGTERM or Ctrl-C KILLED. A run
whose process was killed outright (SIGKILL, a crash of the machine) stays RUNNING in the store; every run records
its host and pid (``forcelang.host``, ``forcelang.pid``), and the next stage on that host marks KILLED every RUNNING
run whose process is gone.

A failing store prints one message to stderr and turns the remaining calls into no-ops (``tracking.on_error:
warn``), or raises ``TrackingError`` after the stage's body (``fail``); the stage's own exceptions pass through
unchanged. mlflow is imported only when tracking is on.
"""

import contextlib
import hashlib
import json
import os
import re
import signal
import socket
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

CONFIG_TAG, KIND_TAG = "forcelang.config", "forcelang.kind"  # kind: pipeline | stage | nested
HOST_TAG, PID_TAG = "forcelang.host", "forcelang.pid"  # the process that runs the run, to end it if it dies
STORE_FILE, ARTIFACTS_DIR = "mlflow.db", "mlartifacts"
# Fail fast against an unreachable server instead of MLflow's 7 retries and 120 s timeouts; a user's values win.
HTTP_ENV_DEFAULTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "15"}
DIGEST_CHARS = 16  # of the data fingerprint, as the MLflow dataset's digest (the store keeps at most 36)
SQLITE_TIMEOUT_S = 30  # busy timeout of the default store, so a reader (the UI) never makes a stage hit a lock


class TrackingError(RuntimeError):
    """The tracking store failed and ``tracking.on_error`` is ``fail``."""


class Terminated(BaseException):
    """SIGTERM arrived while a stage ran (a BaseException, like KeyboardInterrupt, so no ``except Exception`` eats it)."""


def _owner() -> dict[str, str]:
    return {HOST_TAG: socket.gethostname(), PID_TAG: str(os.getpid())}


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(f"signal {signum}")


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Turn SIGTERM into :class:`Terminated` while the stage runs (in the main thread, where signals arrive)."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main else None
    try:
        yield
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)


def find_repo_root(start: Path | None = None) -> Path | None:
    """The project :func:`repo_root` names, or None when no folder at or above the start holds ``dvc.yaml`` or
    ``.dvc`` (outside a project, where a store would land in whatever folder the command runs in)."""
    start = Path(os.environ.get("DVC_ROOT") or start or Path.cwd()).resolve()
    root = next((f for f in (start, *start.parents) if (f / "dvc.yaml").is_file() or (f / ".dvc").is_dir()), None)
    if root is None:
        return None
    tmp = next((i for i in range(len(root.parts) - 2) if root.parts[i : i + 3] == (".dvc", "tmp", "exps")), None)
    return root if tmp is None else Path(*root.parts[:tmp])


def repo_root(start: Path | None = None) -> Path:
    """``DVC_ROOT`` (DVC sets it for every stage) or the nearest folder at or above ``start`` (default: the working
    directory) holding ``dvc.yaml`` or ``.dvc``; inside ``.dvc/tmp/exps/`` (an experiment's copy) the repository;
    ``start`` itself when there is none."""
    return find_repo_root(start) or Path(os.environ.get("DVC_ROOT") or start or Path.cwd()).resolve()


def tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` when set, else ``sqlite:///<repo>/mlflow.db`` (artifacts in ``<repo>/mlartifacts/``)."""
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{repo_root() / STORE_FILE}?timeout={SQLITE_TIMEOUT_S}"


def sqlite_file(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` tracking URI (relative to the working directory unless absolute), None
    for any other store. MLflow creates a missing one on first use, even for a read."""
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri.removeprefix("sqlite:///").split("?")[0])


def flatten_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """``{"DAE_B": {"latent_dim": 16}}`` -> ``{"DAE_B.latent_dim": "16"}``; lists stay one value."""
    flat: dict[str, str] = {}
    for key, value in params.items():
        section = isinstance(value, Mapping) and value
        flat.update(flatten_params(value, f"{prefix}{key}.") if section else {f"{prefix}{key}": str(value)})
    return flat


def select_params(params: Mapping[str, Any], keys: list[str] | None) -> dict[str, str]:
    """The flattened params under ``keys`` (sections or dotted keys); all of them when ``keys`` is None."""
    flat = flatten_params(params)
    under = {key: {k: v for k, v in flat.items() if k == key or k.startswith(f"{key}.")} for key in keys or []}
    if missing := [key for key, found in under.items() if not found]:
        raise KeyError(f"params.yaml has no key {missing[0]!r} (asked for by the stage's tracking keys)")
    return flat if keys is None else {k: v for found in under.values() for k, v in found.items()}


class _Store:
    """The store of one stage process: silent when tracking is off, and after its first failure (``error``)."""

    def __init__(self, config: Mapping[str, Any]) -> None:
        self.config, self.uri, self.error, self._pid = config, tracking_uri(), None, os.getpid()

    def call(self, action: Callable[..., Any], *args: Any) -> Any:
        if not self.config["enabled"] or self.error or os.getpid() != self._pid:  # forked workers never log
            return None
        try:
            import mlflow
            return action(mlflow, *args)
        except Exception as exc:  # whatever the store raises (HTTP, SQLAlchemy, MLflow), the stage goes on
            detail = (str(exc).strip().splitlines() or [""])[0][:240]
            uri = re.sub(r"//[^/@]+@", "//***@", self.uri)
            self.error = f"MLflow tracking failed (store {uri}): {type(exc).__name__}: {detail}"
            if self.config["on_error"] == "warn":
                print(f"forcelang.tracking: {self.error}; the stage's outputs are written but not logged "
                      "(tracking.on_error: warn)", file=sys.stderr)


class StageRun:
    """One MLflow run; a no-op when tracking is off or the store failed, but its arguments are checked either way
    (metric values must be numbers, artifacts must exist), so a misuse fails the same with tracking on or off."""

    def __init__(self, store: _Store, run_id: str | None, parent_id: str | None, stage: str,
                 fingerprint: Mapping[str, Any] | None = None) -> None:
        self.run_id, self._store, self._parent_id, self._stage = run_id, store, parent_id, stage
        self.fingerprint = fingerprint  # the raw data's (rawdata.data_fingerprint), None when not logged

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log ``metrics`` at ``step`` (0 when None). Summaries (``step=None``) also go on the pipeline run: dotted
        names (``in_distribution.DAE_B.PhraseSim``) as they are, plain ones under the stage's name (``trials`` of
        ``train@DAE_B`` -> ``train.DAE_B.trials``), so that stages never overwrite each other there."""
        values = {str(k): float(v) for k, v in metrics.items()}
        prefix = re.sub(r"[^\w./ :-]", "_", self._stage.replace("@", ".")) + "."
        summary = {k if "." in k else prefix + k: v for k, v in values.items()} if step is None else {}
        for run_id, logged in ((self.run_id, values), (self._parent_id, summary)):
            if logged:
                self._store.call(lambda mlflow: mlflow.log_metrics(logged, step=step, run_id=run_id))

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        self._store.call(lambda mlflow: [mlflow.MlflowClient().set_tag(self.run_id, k, v) for k, v in tags.items()])

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        if not Path(path).is_file():
            raise FileNotFoundError(f"tracking: artifact {path} is not a file")
        self._store.call(lambda mlflow: mlflow.log_artifact(str(path), artifact_path, run_id=self.run_id))

    def log_artifacts(self, folder: str | Path, artifact_path: str | None = None) -> None:
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"tracking: artifact folder {folder} is not a folder")
        self._store.call(lambda mlflow: mlflow.log_artifacts(str(folder), artifact_path, run_id=self.run_id))

    def log_translator(self, folder: str | Path, *, model: str, params: Mapping[str, Any],
                       norm_stats: str | Path) -> dict[str, Any] | None:
        """Log the trained model in ``folder`` as an MLflow pyfunc model on this run and register it as
        ``forcelang-<model>`` (``mlflow_models`` params; :func:`forcelang.mlflow_model.log_translator`), the version
        tagged with the data fingerprint, the participants and the git commit, and named ``@paper`` when the stage
        is the faithful default on the shipped data (:func:`_origin`, :func:`forcelang.mlflow_model.paper_check`);
        its reference scale in newtons is the median of ``norm_stats`` (read only when the model is logged). Returns
        its ``model_uri``, ``version`` and ``alias``; None when tracking is off, the store failed or
        ``mlflow_models.log`` is false."""
        config = params["mlflow_models"]
        if set(config) != {"log", "register", "encoder"}:
            raise ValueError(f"params.yaml mlflow_models: expected log, register and encoder, got {dict(config)}")
        if not Path(folder, "config.json").is_file():
            raise FileNotFoundError(f"tracking: {folder} holds no trained model (config.json)")
        if not config["log"]:
            return None
        found = self.fingerprint or {}
        tags = {key: value for key, value in {
            "data.fingerprint": found.get("sha256"),
            "data.n_participants": len(found["participants"]) if "participants" in found else None,
            "data.participants": ",".join(map(str, found.get("participants", []))) or None,
            "git.commit": _git_commit(repo_root()),
        }.items() if value is not None}

        def log(mlflow: Any) -> dict[str, Any]:
            from forcelang import mlflow_model
            from forcelang.preprocess import median_scale
            return mlflow_model.log_translator(mlflow, run_id=self.run_id, model=model, folder=Path(folder),
                                               params=params, reference_scale=median_scale(norm_stats),
                                               encoder=str(config["encoder"]), register=bool(config["register"]),
                                               version_tags={k: str(v) for k, v in tags.items()},
                                               origin=_origin(params))
        logged = self._store.call(log)
        if logged:
            self.set_tags({"forcelang.model_uri": logged["model_uri"],
                           **({"forcelang.model_version": str(logged["version"])} if logged["version"] else {}),
                           **({"forcelang.model_alias": logged["alias"]} if logged.get("alias") else {})})
        return logged

    @contextlib.contextmanager
    def nested(self, name: str, params: Mapping[str, Any] | None = None) -> Iterator["StageRun"]:
        """A child run named ``name`` with ``params``; its summaries go on the pipeline run as this run's do."""
        child_id = self._store.call(_start_run, name, {KIND_TAG: "nested"}, flatten_params(params or {}), self.run_id)
        with _ending(self._store):
            yield StageRun(self._store, child_id, self._parent_id, self._stage, self.fingerprint)


@contextlib.contextmanager
def stage_run(stage: str, params: Mapping[str, Any], *, keys: list[str] | None = None,
              dataset: str | None = None) -> Iterator[StageRun]:
    """Run ``stage`` (named ``DVC_STAGE`` when DVC runs it) as a child of its pipeline run (see Grouping), which is
    RUNNING meanwhile, then FINISHED, KILLED or FAILED as the stage ended (FAILED for good once a stage of it did).
    ``dataset`` (``"training"``, ``"evaluation"``): log the raw data as the run's input dataset in that context, as
    the pipeline run logs it (context ``"pipeline"``)."""
    config = dict(params.get("tracking") or {})  # params.yaml holds every key: no defaults here
    if set(config) != {"enabled", "experiment", "on_error"} or config["on_error"] not in ("warn", "fail"):
        raise ValueError(f"params.yaml tracking: expected enabled, experiment and on_error (warn|fail), got {config}")
    store, stage, stage_params = _Store(config), os.environ.get("DVC_STAGE") or stage, select_params(params, keys)
    parent_id, ended, found = store.call(_open_parent, config["experiment"], params, stage) or (None, None, None)
    run_id = store.call(_start_run, stage, {KIND_TAG: "stage", "dvc.stage": stage}, stage_params, parent_id)
    if dataset and found is not None:
        store.call(_log_dataset, Path(params["data"]["raw_dir"]), found, dataset)
    with _sigterm_raises(), _ending(store, keep=ended), _ending(store):
        yield StageRun(store, run_id, parent_id, stage, found)
    if store.error and config["on_error"] == "fail":
        raise TrackingError(f"{store.error}; the stage's outputs are written (tracking.on_error: fail)")


@contextlib.contextmanager
def _ending(store: _Store, *, keep: str | None = None) -> Iterator[None]:
    """End the innermost active run: FINISHED, KILLED if SIGTERM or Ctrl-C stopped the body, FAILED if it raised
    (the exception passes on unchanged); a ``keep`` status (a pipeline run that FAILED or was KILLED) stays."""
    status = "FAILED"
    try:
        yield
        status = keep or "FINISHED"
    except (Terminated, KeyboardInterrupt):
        status = keep or "KILLED"
        raise
    finally:
        store.call(lambda mlflow: mlflow.end_run(status))


def _end_orphans(mlflow: Any) -> None:
    """Mark KILLED the RUNNING runs of this host whose process is gone (killed outright, never ended)."""
    host, client = socket.gethostname(), mlflow.MlflowClient()
    for run in mlflow.search_runs(filter_string=f"attributes.status = 'RUNNING' AND tags.`{HOST_TAG}` = '{host}'",
                                  search_all_experiments=True, output_format="list"):
        pid = int(run.data.tags.get(PID_TAG, "0"))
        if pid != os.getpid() and not _alive(pid):
            client.set_terminated(run.info.run_id, "KILLED")


def _git(args: list[str], cwd: Path) -> str | None:
    """The output of ``git <args>`` in ``cwd``; None when git fails (no repository, no commit, no git)."""
    import subprocess
    try:
        done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def _git_commit(root: Path) -> str | None:
    """The checked-out commit of ``root`` (None outside a git repository)."""
    return (_git(["rev-parse", "HEAD"], root) or "").strip() or None


def _origin(params: Mapping[str, Any]) -> Any:
    """The :class:`~forcelang.mlflow_model.Origin` of a train stage's registration, which decides whether its version
    becomes ``@paper``: the DVC experiment that runs the stage (``DVC_EXP_NAME``); for a plain pipeline run also
    ``params.yaml`` as committed at git HEAD and whether ``data.raw_dir`` holds exactly its committed files (tracked
    by git, nothing changed, added or removed), both read in the working directory, the project root DVC runs a
    stage in."""
    import yaml

    from forcelang.mlflow_model import Origin

    if exp_name := os.environ.get("DVC_EXP_NAME"):
        return Origin(exp_name=exp_name)
    cwd = Path.cwd()
    try:
        committed = yaml.safe_load(_git(["show", "HEAD:./params.yaml"], cwd) or "")
    except yaml.YAMLError:
        committed = None
    raw_dir = str((params.get("data") or {}).get("raw_dir") or "")
    tracked = raw_dir and _git(["ls-files", "--", raw_dir], cwd)
    changed = _git(["status", "--porcelain", "--untracked-files=all", "--", raw_dir], cwd) if tracked else None
    return Origin(committed_params=committed if isinstance(committed, dict) else None,
                  data_committed=bool(tracked) and changed == "")


def _alive(pid: int) -> bool:
    with contextlib.suppress(PermissionError):  # another user's process is alive too
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
    return pid > 0


def raw_dataset(raw_dir: Path, fingerprint: Mapping[str, Any]) -> Any:
    """The raw data as an MLflow dataset (the UI's Dataset column): named by its path in the project and its
    participant count, that path as source (no machine path), the data fingerprint as digest, and the participants' ``trials.csv`` rows (with a
    ``participant`` column) as its schema and profile. None when a trials.csv does not read (ingest reports it)."""
    import pandas as pd
    from mlflow.data.pandas_dataset import from_pandas

    from forcelang.rawdata.manifest import dataset_name
    from forcelang.rawdata.layout import TRIALS

    participants = list(fingerprint["participants"])
    try:
        frames = [pd.read_csv(raw_dir / p / TRIALS, dtype=str, keep_default_na=False).assign(participant=p)
                  for p in participants if (raw_dir / p / TRIALS).is_file()]
    except (OSError, ValueError):
        return None
    table = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame({"participant": []})
    with warnings.catch_warnings():  # MLflow registers its local-file source twice and warns that a path fits both
        warnings.filterwarnings("ignore", message="The specified dataset source can be interpreted in multiple ways")
        name = dataset_name(raw_dir)
        return from_pandas(table, source=name, digest=str(fingerprint["sha256"])[:DIGEST_CHARS],
                           name=f"{name} ({len(participants)} participants)")


def _log_dataset(mlflow: Any, raw_dir: Path, fingerprint: Mapping[str, Any], context: str) -> None:
    """Log :func:`raw_dataset` as the active run's input in ``context`` (nothing when it does not read)."""
    data = raw_dataset(raw_dir, fingerprint)
    if data is not None:
        mlflow.log_input(data, context=context)


def _open_parent(mlflow: Any, experiment: str, params: Mapping[str, Any],
                 stage: str) -> tuple[str, str | None, dict | None]:
    """Make the pipeline run active: the newest with this configuration's key that holds no run of ``stage`` yet,
    or a new one with all params, the ``data.*`` tags and the raw data as its input dataset. Returns its id, its
    status if FAILED or KILLED, and the raw data's fingerprint (None without a raw folder)."""
    from mlflow.tracking.context.registry import resolve_tags
    for name, value in HTTP_ENV_DEFAULTS.items():
        os.environ.setdefault(name, value)
    uri = tracking_uri()
    mlflow.set_tracking_uri(uri)
    if mlflow.get_experiment_by_name(experiment) is None and uri.startswith("sqlite:///"):  # else the server decides
        db_folder = sqlite_file(uri).parent
        mlflow.create_experiment(experiment, (db_folder / ARTIFACTS_DIR / re.sub(r"\W", "_", experiment)).as_uri())
    mlflow.set_experiment(experiment)
    _end_orphans(mlflow)
    exp_name, raw_dir = os.environ.get("DVC_EXP_NAME"), (params.get("data") or {}).get("raw_dir")
    tags = {KIND_TAG: "pipeline", **({"dvc.exp_name": exp_name} if exp_name else {})}
    found = None
    if raw_dir and Path(raw_dir).is_dir():
        from forcelang.rawdata.fingerprint import data_fingerprint
        found = data_fingerprint(Path(raw_dir))
        tags.update({"data.fingerprint": str(found["sha256"]), "data.n_participants": str(len(found["participants"])),
                     "data.participants": ",".join(map(str, found["participants"]))})
    # the key: these tags, the params and the git commit that start_run will record (mlflow.source.git.commit)
    key = json.dumps([resolve_tags().get("mlflow.source.git.commit"), tags, params], sort_keys=True, default=str)
    tags[CONFIG_TAG] = hashlib.sha256(key.encode()).hexdigest()[:20]
    runs = mlflow.search_runs(filter_string=f"tags.`{CONFIG_TAG}` = '{tags[CONFIG_TAG]}'", max_results=1,
                              order_by=["attributes.start_time DESC"], output_format="list")
    if runs and not mlflow.search_runs(filter_string=f"tags.mlflow.parentRunId = '{runs[0].info.run_id}' AND "
                                       f"tags.`dvc.stage` = '{stage}'", max_results=1, output_format="list"):
        run_id = mlflow.start_run(run_id=runs[0].info.run_id).info.run_id
        mlflow.set_tags(_owner())  # this process runs the pipeline run now
        return run_id, runs[0].info.status if runs[0].info.status in ("FAILED", "KILLED") else None, found
    run = mlflow.start_run(run_name=exp_name or f"pipeline {time.strftime('%Y-%m-%d %H:%M:%S')}",
                           tags={**tags, **_owner()})
    mlflow.log_params(flatten_params(params))
    if found is not None:
        _log_dataset(mlflow, Path(raw_dir), found, "pipeline")
    return run.info.run_id, False, found


def _start_run(mlflow: Any, name: str, tags: dict[str, str], params: Mapping[str, str], parent_id: str) -> str:
    run_id = mlflow.start_run(run_name=name, nested=True, parent_run_id=parent_id, tags={**tags, **_owner()}).info.run_id
    mlflow.log_params(dict(params), run_id=run_id)
    return run_id

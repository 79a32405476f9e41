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
Every run carries the ``mlflow.source.*`` tags of the stage's script and its start time on the stage's clock.

The stage process itself never imports mlflow: ``stage_run`` starts a tracking agent beside it
(:mod:`forcelang.tracking_agent`), which imports mlflow and opens the store while the stage imports and works, and
runs every call the stage makes, in order. The stage waits for it only when it ends (and for a logged model's URI),
so that every run is in the store when the stage's process exits.

Endings: a stage that returns ends FINISHED, one that raises FAILED, one stopped by SIGTERM or Ctrl-C KILLED. A stage
killed outright (SIGKILL) leaves its agent to end its runs KILLED. A run whose agent died too (a crash of the
machine, a kill of the whole process group) stays RUNNING in the store; every run records the host and pid of its
agent (``forcelang.host``, ``forcelang.pid``), and the next stage on that host marks KILLED every RUNNING run whose
process is gone, and FAILED every logged model such a process left PENDING.

A moved or copied project: before its first call, a stage re-roots a SQLite store that was recorded in another
folder (:mod:`forcelang.tracking_store`), so that it reads and writes artifacts in its own folder, never in the one
it was copied from.

A failing store prints one message to stderr and turns the remaining calls into no-ops (``tracking.on_error:
warn``), or raises ``TrackingError`` after the stage's body (``fail``); the stage's own exceptions pass through
unchanged. With tracking off there is no agent, and nothing imports mlflow.
"""

import contextlib
import json
import os
import re
import signal
import sqlite3
import sys
import threading
import time
import weakref
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from forcelang.tracking_agent import (  # noqa: F401 (names the stages and their callers use from here)
    ARTIFACTS_DIR, CONFIG_TAG, DIGEST_CHARS, HOST_TAG, KIND_TAG, PID_TAG, STORE_FILE, _masked, alive, failure,
    flatten_params, owner, raw_dataset, sqlite_file)
from forcelang.tracking_store import follow_move

SQLITE_TIMEOUT_S = 30  # busy timeout of the default store, so a reader (the UI) never makes a stage hit a lock


class TrackingError(RuntimeError):
    """The tracking store failed and ``tracking.on_error`` is ``fail``."""


class Terminated(BaseException):
    """SIGTERM arrived while a stage ran (a BaseException, like KeyboardInterrupt, so no ``except Exception`` eats it)."""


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


def select_params(params: Mapping[str, Any], keys: list[str] | None) -> dict[str, str]:
    """The flattened params under ``keys`` (sections or dotted keys); all of them when ``keys`` is None."""
    flat = flatten_params(params)
    under = {key: {k: v for k, v in flat.items() if k == key or k.startswith(f"{key}.")} for key in keys or []}
    if missing := [key for key, found in under.items() if not found]:
        raise KeyError(f"params.yaml has no key {missing[0]!r} (asked for by the stage's tracking keys)")
    return flat if keys is None else {k: v for found in under.values() for k, v in found.items()}


_WITH_CHANNEL: "weakref.WeakSet[_Store]" = weakref.WeakSet()  # the stores a forked child must let go of


def _forget_channels() -> None:
    for store in list(_WITH_CHANNEL):
        store._forget()


os.register_at_fork(after_in_child=_forget_channels)


class _Store:
    """The stage's end of its tracking agent (:mod:`forcelang.tracking_channel`): each call is one JSON line to the
    agent, answered with a reference to its result. Silent when tracking is off, after the first failure
    (``error``, printed once under ``on_error: warn``), and in forked workers."""

    def __init__(self, config: Mapping[str, Any]) -> None:
        self.config, self.uri, self.error, self._pid = config, tracking_uri(), None, os.getpid()
        self._channel: Any = None
        self._local: Any = None  # an agent in this process, where mlflow is imported already (nothing to hide)
        self._count = 0

    def call(self, op: str, *args: Any) -> dict | None:
        """Send ``op(*args)`` (:data:`forcelang.tracking_agent.OPS`); returns a reference to its result."""
        if not self.config["enabled"] or self.error or os.getpid() != self._pid:  # forked workers never log
            return None
        if self._channel is None and self._local is None:
            self._start()
            if self.error:
                return None
        self._count += 1
        call = {"op": op, "args": list(args), "ref": self._count}
        if self._local is not None:
            self._local.run(json.loads(json.dumps(call, default=str)))  # what an agent process would receive
            self._learn(self._local.error)
        elif not self._channel.send(call):
            self._lost()
        return {"$ref": self._count}

    def value(self, ref: dict | None) -> Any:
        """The result of the call ``ref`` names, once the agent has run it (None when it failed or is silent)."""
        if ref is None or self.error or os.getpid() != self._pid:
            return None
        if self._local is not None:
            return self._local.value(ref)
        if self._channel is None or not self._channel.send({"op": "value", "args": [ref]}):
            return None
        answer = self._channel.answer()
        if answer is None:
            self._lost()
            return None
        self._learn(answer.get("error"))
        return answer.get("value")

    def close(self) -> None:
        """Wait until the agent has logged every call; its failure, if any, becomes :attr:`error`."""
        if self._channel is None or os.getpid() != self._pid:
            return
        channel, self._channel = self._channel, None
        answer = channel.close()
        if answer is None:
            self._lost()
        else:
            self._learn(answer.get("error"))

    def _start(self) -> None:
        global _EARLY
        early, _EARLY = _EARLY, None
        if not self._follow_move():
            if early is not None:
                early.close()
            return
        if early is not None and (early.on_error, early.uri) == (self.config["on_error"], self.uri):
            self._channel = early  # opened with the process (start_early), for this store
        elif early is not None:
            early.close()
        if self._channel is None and "mlflow" in sys.modules:  # a process that uses MLflow itself (a notebook,
            from forcelang.tracking_agent import Agent         # a test): log from here, there is no import to hide
            self._local = Agent(self.uri)
            return
        if self._channel is None:
            from forcelang.tracking_channel import open_channel
            try:
                self._channel = open_channel(self.config["on_error"], self.uri, _script())
            except OSError as exc:
                self._learn(failure(exc, self.uri))
                return
        _WITH_CHANNEL.add(self)

    def _follow_move(self) -> bool:
        """Re-root a SQLite store that was recorded in another folder (:mod:`forcelang.tracking_store`) before
        anything is logged, so that a moved or copied project logs into its own folder; False when the store cannot
        be checked or written (:attr:`error`): then nothing is logged, least of all into the folder it came from."""
        db = sqlite_file(self.uri)
        if db is None:
            return True
        try:
            move = follow_move(db)
        except (sqlite3.Error, OSError) as exc:
            self._learn(failure(exc, self.uri))
            return False
        if move is not None:
            print(move.message(), file=sys.stderr)
        return True

    def _forget(self) -> None:
        """In a forked worker: let go of the agent's channel, so that only the stage can end its session."""
        channel, self._channel = self._channel, None
        if channel is not None:
            channel.forget()

    def _lost(self) -> None:
        self._channel = None
        self._learn(f"MLflow tracking failed (store {_masked(self.uri)}): the tracking agent stopped before it "
                    "answered (see its output above, or the agent server's log)")

    def _learn(self, error: str | None) -> None:
        if error and not self.error:
            self.error = error
            if self.config["on_error"] == "warn":
                print(f"forcelang.tracking: {self.error}; the stage's outputs are written but not logged "
                      "(tracking.on_error: warn)", file=sys.stderr)


def _script() -> str:
    return sys.argv[0] if sys.argv and sys.argv[0] != "-m" else ""


_EARLY: Any = None  # the channel start_early opened, until a stage_run takes it


def start_early(script: str, params_file: str | Path = "params.yaml") -> None:
    """Open the tracking agent of the stage ``script`` now, when tracking is on in ``params_file``, for the
    ``stage_run`` this process will open: the ``stages`` package calls this before the stage imports torch or
    sentence-transformers, so that a new agent imports mlflow meanwhile. Any problem with the file is left for the
    stage to report; an agent no stage takes ends with the process."""
    global _EARLY
    if _EARLY is not None or "mlflow" in sys.modules:
        return
    try:
        import yaml

        from forcelang.tracking_channel import open_channel

        config = yaml.safe_load(Path(params_file).read_text(encoding="utf-8"))["tracking"]
        if config["enabled"] is True and config["on_error"] in ("warn", "fail"):
            _EARLY = open_channel(config["on_error"], tracking_uri(), script)
    except Exception:  # a missing or broken params.yaml, or no agent: the stage's own checks say what is wrong
        _EARLY = None


class StageRun:
    """One MLflow run; a no-op when tracking is off or the store failed, but its arguments are checked either way
    (metric values must be numbers, artifacts must exist), so a misuse fails the same with tracking on or off."""

    def __init__(self, store: _Store, run: dict | None, parent: dict | None, stage: str,
                 fingerprint: Mapping[str, Any] | None = None) -> None:
        self._run, self._store, self._parent, self._stage = run, store, parent, stage
        self.fingerprint = fingerprint  # the raw data's (rawdata.data_fingerprint), None when not logged

    @property
    def run_id(self) -> str | None:
        """The MLflow run id (waits for the agent to have created the run; None when not logged)."""
        return self._store.value(self._run)

    @property
    def _parent_id(self) -> str | None:
        return self._store.value(self._parent)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log ``metrics`` at ``step`` (0 when None). Summaries (``step=None``) also go on the pipeline run: dotted
        names (``in_distribution.DAE_B.PhraseSim``) as they are, plain ones under the stage's name (``trials`` of
        ``train@DAE_B`` -> ``train.DAE_B.trials``), so that stages never overwrite each other there."""
        values = {str(k): float(v) for k, v in metrics.items()}
        prefix = re.sub(r"[^\w./ :-]", "_", self._stage.replace("@", ".")) + "."
        summary = {k if "." in k else prefix + k: v for k, v in values.items()} if step is None else {}
        for run, logged in ((self._run, values), (self._parent, summary)):
            if logged and run is not None:
                self._store.call("log_metrics", logged, step, run)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        if self._run is not None:
            self._store.call("set_tags", self._run, {str(k): str(v) for k, v in tags.items()})

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        if not Path(path).is_file():
            raise FileNotFoundError(f"tracking: artifact {path} is not a file")
        if self._run is not None:
            self._store.call("log_artifact", str(Path(path).resolve()), artifact_path, self._run)

    def log_artifacts(self, folder: str | Path, artifact_path: str | None = None) -> None:
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"tracking: artifact folder {folder} is not a folder")
        if self._run is not None:
            self._store.call("log_artifacts", str(Path(folder).resolve()), artifact_path, self._run)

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
        if not config["log"] or self._run is None:
            return None
        found = self.fingerprint or {}
        tags = {key: value for key, value in {
            "data.fingerprint": found.get("sha256"),
            "data.n_participants": len(found["participants"]) if "participants" in found else None,
            "data.participants": ",".join(map(str, found.get("participants", []))) or None,
            "git.commit": _git_commit(repo_root()),
        }.items() if value is not None}

        from forcelang.preprocess import median_scale

        arguments = {"folder": str(Path(folder).resolve()), "model": model, "params": params,
                     "reference_scale": median_scale(norm_stats), "encoder": str(config["encoder"]),
                     "register": bool(config["register"]), "version_tags": {k: str(v) for k, v in tags.items()}}
        return self._store.value(self._store.call("log_translator", self._run, arguments, _origin(params)))

    @contextlib.contextmanager
    def nested(self, name: str, params: Mapping[str, Any] | None = None) -> Iterator["StageRun"]:
        """A child run named ``name`` with ``params``; its summaries go on the pipeline run as this run's do."""
        child = self._store.call("start_run", name, {KIND_TAG: "nested"}, flatten_params(params or {}), self._run,
                                 time.time()) if self._run is not None else None
        with _ending(self._store):
            yield StageRun(self._store, child, self._parent, self._stage, self.fingerprint)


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
    found = _fingerprint(params) if config["enabled"] else None
    opened = store.call("open_parent", config["experiment"], params, stage, found, os.environ.get("DVC_EXP_NAME"),
                        time.time())
    parent = {**opened, "item": 0} if opened else None
    run = store.call("start_run", stage, {KIND_TAG: "stage", "dvc.stage": stage}, stage_params, parent, time.time())
    if dataset and found is not None:
        store.call("log_dataset", params["data"]["raw_dir"], found, dataset)
    try:
        with _sigterm_raises(), _ending(store, keep={**opened, "item": 1} if opened else None), _ending(store):
            yield StageRun(store, run, parent, stage, found)
    finally:
        store.close()
    if store.error and config["on_error"] == "fail":
        raise TrackingError(f"{store.error}; the stage's outputs are written (tracking.on_error: fail)")


def _fingerprint(params: Mapping[str, Any]) -> dict | None:
    """The raw data's fingerprint (:func:`forcelang.rawdata.fingerprint.data_fingerprint`), None without a raw folder."""
    raw_dir = (params.get("data") or {}).get("raw_dir")
    if not raw_dir or not Path(raw_dir).is_dir():
        return None
    from forcelang.rawdata.fingerprint import data_fingerprint
    return data_fingerprint(Path(raw_dir))


@contextlib.contextmanager
def _ending(store: _Store, *, keep: dict | None = None) -> Iterator[None]:
    """End the innermost active run: FINISHED, KILLED if SIGTERM or Ctrl-C stopped the body, FAILED if it raised
    (the exception passes on unchanged); ``keep`` refers to a status that stays (a pipeline run that FAILED or was
    KILLED)."""
    status = "FAILED"
    try:
        yield
        status = "FINISHED"
    except (Terminated, KeyboardInterrupt):
        status = "KILLED"
        raise
    finally:
        store.call("end_run", status, keep)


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


def _origin(params: Mapping[str, Any]) -> dict[str, Any]:
    """The fields of the :class:`~forcelang.mlflow_model.Origin` of a train stage's registration, which decides whether its version
    becomes ``@paper``: the DVC experiment that runs the stage (``DVC_EXP_NAME``); for a plain pipeline run also
    ``params.yaml`` as committed at git HEAD and whether ``data.raw_dir`` holds exactly its committed files (tracked
    by git, nothing changed, added or removed), both read in the working directory, the project root DVC runs a
    stage in."""
    import yaml

    if exp_name := os.environ.get("DVC_EXP_NAME"):
        return {"exp_name": exp_name}
    cwd = Path.cwd()
    try:
        committed = yaml.safe_load(_git(["show", "HEAD:./params.yaml"], cwd) or "")
    except yaml.YAMLError:
        committed = None
    raw_dir = str((params.get("data") or {}).get("raw_dir") or "")
    tracked = raw_dir and _git(["ls-files", "--", raw_dir], cwd)
    changed = _git(["status", "--porcelain", "--untracked-files=all", "--", raw_dir], cwd) if tracked else None
    return {"committed_params": committed if isinstance(committed, dict) else None,
            "data_committed": bool(tracked) and changed == ""}



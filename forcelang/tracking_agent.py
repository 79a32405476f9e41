"""The process that talks to MLflow for a stage, so that the stage itself never imports mlflow (about 3 s of CPU
per process): an agent process of the stage's own, or a session that the agent server forks for it
(:mod:`forcelang.tracking_channel` says which).

An agent reads one JSON line per call, ``{"op", "args", "ref"}``, and runs ``OPS[op](mlflow, *args)`` in the order
sent. An argument ``{"$ref": n}`` (``"item": i``: its i-th element) stands for the result of call ``n``, so the
stage never waits for a run id. Two calls answer, one line each: ``value`` (the result of a call, once the agent has
got there) and ``close`` (everything is logged). After the first failure the agent runs nothing more and answers
every question with it; the stage reports it. If the input ends without ``close`` (the stage was killed), every
run still open ends KILLED. SIGINT and SIGTERM are ignored: a Ctrl-C or a stop reaches the stage, which ends its runs
and closes.

    python -m forcelang.tracking_agent SCRIPT URI                 # one stage's agent, on stdin / stdout
    python -m forcelang.tracking_agent --server SOCKET IDLE_S     # the agent server

The server imports mlflow and everything a session runs, then forks a session for each connection. A session's
first line is the stage's hello (working directory, environment, script, store URI), which it takes on
before it runs the stage's calls. The server leaves once no stage has connected for IDLE_S seconds, under the
socket's lock file, so that a stage never connects to a server on its way out.

A failing store is one line on the stage's stderr, the stage's: :func:`failure` names the root of the error's chain
(``attempt to write a readonly database``, ``database or disk is full``, ``No space left on device``), not the
first line of MLflow's or SQLAlchemy's wrapper. What MLflow, SQLAlchemy and alembic log while a call runs is held
back (:class:`_HeldLogs`) and passed on to their handlers once the call has succeeded; a failed call's records go
to the agent server's log (``agent-*.log`` beside its socket) and nowhere else, so neither the stage's own agent
(whose stderr is the stage's) nor a process that logs in itself prints MLflow's traceback of it. After a failure the
agent lets go of its open runs without a word to the store, so that MLflow's exit handler does not try the store
again.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import signal
import socket
import sys
import time
import traceback
import warnings
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Mapping

from forcelang.tracking_store import ARTIFACTS_DIR

CONFIG_TAG, KIND_TAG = "forcelang.config", "forcelang.kind"  # kind: pipeline | stage | nested
HOST_TAG, PID_TAG = "forcelang.host", "forcelang.pid"  # the process that runs the run, to end it if it dies
STORE_FILE = "mlflow.db"  # the project's store, beside its ARTIFACTS_DIR
# Fail fast against an unreachable server instead of MLflow's 7 retries and 120 s timeouts; a user's values win.
HTTP_ENV_DEFAULTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "15"}
DIGEST_CHARS = 16  # of the data fingerprint, as the MLflow dataset's digest (the store keeps at most 36)


def owner() -> dict[str, str]:
    """The tags that name the process running a run (to end it if that process dies)."""
    return {HOST_TAG: socket.gethostname(), PID_TAG: str(os.getpid())}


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


def failure(exc: BaseException, uri: str) -> str:
    """The one-line message of a failed store call: the store (credentials masked), and the type and first line of
    the error's root cause (:func:`root_cause`)."""
    cause = root_cause(exc)
    detail = (str(cause).strip().splitlines() or [""])[0][:240]
    return f"MLflow tracking failed (store {_masked(uri)}): {type(cause).__name__}: {detail}"


def root_cause(exc: BaseException) -> BaseException:
    """The innermost error of ``exc``'s explicit chain: a SQLAlchemy error's ``orig`` (the database driver's own,
    ``sqlite3.OperationalError: attempt to write a readonly database``), else ``__cause__`` (``raise ... from``), as
    long as there is one. MLflow raises ``MlflowException(message=e) from e`` around SQLAlchemy's error, whose first
    line may be a note (``(raised as a result of Query-invoked autoflush; ...)``) rather than what went wrong."""
    seen = {id(exc)}
    while True:
        inner = getattr(exc, "orig", None)
        if not isinstance(inner, BaseException):
            inner = exc.__cause__
        if inner is None or id(inner) in seen:
            return exc
        seen.add(id(inner))
        exc = inner


def _masked(uri: str) -> str:
    return re.sub(r"//[^/@]+@", "//***@", uri)


def alive(pid: int) -> bool:
    """Whether process ``pid`` of this host is running: not gone, and not a zombie (an agent whose stage died is
    orphaned, and waits for whatever adopts it to reap it)."""
    with contextlib.suppress(PermissionError):  # another user's process is alive too
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
    with contextlib.suppress(OSError, IndexError):  # /proc/PID/stat: "pid (name) state ..."; Linux only
        if Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] == "Z":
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



def open_parent(mlflow: Any, experiment: str, params: Mapping[str, Any], stage: str, fingerprint: dict | None,
                exp_name: str | None, at: float) -> tuple[str, str | None]:
    """Make the pipeline run active: the newest with this configuration's key that holds no run of ``stage`` yet,
    or a new one with all params, the ``data.*`` tags and the raw data as its input dataset. Returns its id and its
    status if FAILED or KILLED (which it keeps)."""
    from mlflow.tracking.context.registry import resolve_tags

    if mlflow.get_experiment_by_name(experiment) is None and mlflow.get_tracking_uri().startswith("sqlite:///"):
        db_folder = sqlite_file(mlflow.get_tracking_uri()).absolute().parent  # a server decides its own root
        mlflow.create_experiment(experiment, (db_folder / ARTIFACTS_DIR / re.sub(r"\W", "_", experiment)).as_uri())
    experiment_id = mlflow.set_experiment(experiment).experiment_id
    end_orphans(mlflow)
    tags = {KIND_TAG: "pipeline", **({"dvc.exp_name": exp_name} if exp_name else {})}
    if fingerprint is not None:
        tags.update({"data.fingerprint": str(fingerprint["sha256"]),
                     "data.n_participants": str(len(fingerprint["participants"])),
                     "data.participants": ",".join(map(str, fingerprint["participants"]))})
    # the key: these tags, the params and the git commit that the run records (mlflow.source.git.commit)
    key = json.dumps([resolve_tags().get("mlflow.source.git.commit"), tags, params], sort_keys=True, default=str)
    tags[CONFIG_TAG] = hashlib.sha256(key.encode()).hexdigest()[:20]
    runs = mlflow.search_runs(filter_string=f"tags.`{CONFIG_TAG}` = '{tags[CONFIG_TAG]}'", max_results=1,
                              order_by=["attributes.start_time DESC"], output_format="list")
    if runs and not mlflow.search_runs(filter_string=f"tags.mlflow.parentRunId = '{runs[0].info.run_id}' AND "
                                       f"tags.`dvc.stage` = '{stage}'", max_results=1, output_format="list"):
        run_id = mlflow.start_run(run_id=runs[0].info.run_id).info.run_id
        mlflow.set_tags(owner())  # this process runs the pipeline run now
        return run_id, runs[0].info.status if runs[0].info.status in ("FAILED", "KILLED") else None
    run_id = start_run(mlflow, exp_name or f"pipeline {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(at))}",
                       tags, flatten_params(params), None, at, experiment_id)
    if fingerprint is not None:
        log_dataset(mlflow, params["data"]["raw_dir"], fingerprint, "pipeline")
    return run_id, None


def start_run(mlflow: Any, name: str, tags: Mapping[str, str], params: Mapping[str, str], parent_id: str | None,
              at: float, experiment_id: str | None = None) -> str:
    """Create a run that started at ``at`` (the stage's clock, not the agent's) as a child of ``parent_id`` (in its
    experiment) or in ``experiment_id``, make it the active run and log its ``params``; returns its id."""
    from mlflow.tracking.context.registry import resolve_tags

    client = mlflow.MlflowClient()
    experiment_id = client.get_run(parent_id).info.experiment_id if parent_id else experiment_id
    tags = {**tags, **owner(), **({"mlflow.parentRunId": parent_id} if parent_id else {})}
    run = client.create_run(experiment_id, start_time=int(at * 1000), tags=resolve_tags(tags), run_name=name)
    mlflow.start_run(run_id=run.info.run_id, nested=mlflow.active_run() is not None)
    mlflow.log_params(dict(params), run_id=run.info.run_id)
    return run.info.run_id


def end_orphans(mlflow: Any) -> None:
    """Mark KILLED the RUNNING runs of this host whose process is gone (killed outright, never ended), and FAILED the
    logged models such a process left PENDING (killed, or out of disk, while it logged one: MLflow marks a model
    FAILED itself only when ``log_model`` raises and the store can still be written), whatever its run's status now."""
    from mlflow.entities import LoggedModelStatus
    from mlflow.exceptions import MlflowException

    host, client = socket.gethostname(), mlflow.MlflowClient()

    def dead(tags: Mapping[str, str]) -> bool:
        pid = int(tags.get(PID_TAG, "0") or "0")
        return tags.get(HOST_TAG) == host and pid != os.getpid() and not alive(pid)

    for run in mlflow.search_runs(filter_string=f"attributes.status = 'RUNNING' AND tags.`{HOST_TAG}` = '{host}'",
                                  search_all_experiments=True, output_format="list"):
        if dead(run.data.tags):
            client.set_terminated(run.info.run_id, "KILLED")
    experiments = [e.experiment_id for e in mlflow.search_experiments()]
    pending = mlflow.search_logged_models(experiment_ids=experiments, filter_string="status = 'PENDING'",
                                          output_format="list") if experiments else []
    for model in pending:
        if not model.source_run_id:
            continue
        try:
            tags = client.get_run(model.source_run_id).data.tags
        except MlflowException:  # its run is gone for good: not one of ours to judge
            continue
        if dead(tags):
            client.finalize_logged_model(model.model_id, LoggedModelStatus.FAILED)


def log_dataset(mlflow: Any, raw_dir: str, fingerprint: Mapping[str, Any], context: str) -> None:
    """Log the raw data (:func:`forcelang.tracking.raw_dataset`) as the active run's input in ``context``."""
    data = raw_dataset(Path(raw_dir), fingerprint)
    if data is not None:
        mlflow.log_input(data, context=context)


def log_metrics(mlflow: Any, metrics: Mapping[str, float], step: int | None, run_id: str) -> None:
    mlflow.log_metrics(dict(metrics), step=step, run_id=run_id)


def set_tags(mlflow: Any, run_id: str, tags: Mapping[str, Any]) -> None:
    client = mlflow.MlflowClient()
    for key, value in tags.items():
        client.set_tag(run_id, key, value)


def log_artifact(mlflow: Any, path: str, artifact_path: str | None, run_id: str) -> None:
    mlflow.log_artifact(path, artifact_path, run_id=run_id)


def log_artifacts(mlflow: Any, folder: str, artifact_path: str | None, run_id: str) -> None:
    mlflow.log_artifacts(folder, artifact_path, run_id=run_id)


def log_translator(mlflow: Any, run_id: str, arguments: Mapping[str, Any], origin: Mapping[str, Any]) -> dict:
    """:func:`forcelang.mlflow_model.log_translator` on the active run ``run_id``, and its URI, version and alias as
    the run's tags."""
    from forcelang import mlflow_model

    logged = mlflow_model.log_translator(mlflow, run_id=run_id, folder=Path(arguments["folder"]),
                                         origin=mlflow_model.Origin(**origin),
                                         **{k: v for k, v in arguments.items() if k != "folder"})
    set_tags(mlflow, run_id, {"forcelang.model_uri": logged["model_uri"],
                              **({"forcelang.model_version": str(logged["version"])} if logged["version"] else {}),
                              **({"forcelang.model_alias": logged["alias"]} if logged.get("alias") else {})})
    return logged


def end_run(mlflow: Any, status: str, keep: str | None = None) -> None:
    """End the innermost active run with ``status``, or ``keep`` (a pipeline run that FAILED or was KILLED)."""
    mlflow.end_run(keep or status)


OPS: dict[str, Callable[..., Any]] = {f.__name__: f for f in (
    open_parent, start_run, log_dataset, log_metrics, set_tags, log_artifact, log_artifacts, log_translator, end_run)}


def _active_runs(mlflow: Any) -> list:
    """MLflow's stack of active runs in this thread (the one its fluent API pushes ``start_run`` onto and its exit
    handler ends); an empty list where a version keeps it elsewhere."""
    stack = getattr(getattr(getattr(mlflow, "tracking", None), "fluent", None), "_active_run_stack", None)
    found = stack.get() if stack is not None else None
    return found if isinstance(found, list) else []


#: The loggers of the libraries a store call runs through: what they log during a failed call is that failure again.
STORE_LOGGERS = ("mlflow", "sqlalchemy", "alembic", "huey", "urllib3", "requests")


class _HeldLogs(logging.Handler):
    """Holds every log record of this process while one call runs (:meth:`Agent._attempt`): every logger that has
    handlers (MLflow's own, ``sqlalchemy.engine``, ``alembic``, the root) hands its records here instead. On the way
    out the loggers get their handlers back; :meth:`pass_on` then gives each record to them as if it had never been
    held, :meth:`drop` forgets those of :data:`STORE_LOGGERS` and passes on the others (another thread's, in a
    process that logs in itself)."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []
        self._saved: list[tuple[logging.Logger, list[logging.Handler], bool]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def __enter__(self) -> "_HeldLogs":
        loggers = [logging.getLogger(), *(found for found in list(logging.Logger.manager.loggerDict.values())
                                          if isinstance(found, logging.Logger) and found.handlers)]
        for logger in loggers:
            self._saved.append((logger, logger.handlers, logger.propagate))
            logger.handlers, logger.propagate = [self], False
        return self

    def __exit__(self, *exc: Any) -> None:
        for logger, handlers, propagate in reversed(self._saved):
            logger.handlers, logger.propagate = handlers, propagate
        self._saved.clear()

    def pass_on(self) -> None:
        records, self.records = self.records, []
        for record in records:
            logging.getLogger(record.name).handle(record)

    def drop(self) -> None:
        self.records = [r for r in self.records if r.name.partition(".")[0] not in STORE_LOGGERS]
        self.pass_on()


class Agent:
    """Runs the calls of one stage, in order, until the first failure. ``log_failures``: what MLflow logged during a
    failed call goes to this process's log handlers (the agent server's log); otherwise it is dropped, the failure
    being the stage's one line (the module docstring)."""

    def __init__(self, uri: str, *, log_failures: bool = False) -> None:
        self.uri, self.results, self.error, self._mlflow = uri, {}, None, None
        self._log_failures, self._outer_runs = log_failures, 0

    def run(self, call: Mapping[str, Any]) -> None:
        def work(mlflow: Any) -> None:
            args = [self._resolve(a) for a in call["args"]]
            self.results[call["ref"]] = OPS[call["op"]](mlflow, *args)

        self._attempt(work)

    def _attempt(self, work: Callable[[Any], None]) -> None:
        """``work(mlflow)`` unless a call failed already; what it logs is held while it runs (the module docstring),
        and an error it raises becomes :attr:`error`."""
        if self.error:
            return
        try:
            mlflow = self.mlflow  # imported before the logs are held: the import sets MLflow's loggers up
        except Exception as exc:
            self.error = failure(exc, self.uri)
            return
        with _HeldLogs() as held:
            try:
                work(mlflow)
            except Exception as exc:  # whatever the store raises (HTTP, SQLAlchemy, MLflow), the stage goes on
                self.error = failure(exc, self.uri)
                self._let_go()
        if self.error and not self._log_failures:
            held.drop()
        else:
            held.pass_on()

    @property
    def mlflow(self) -> Any:
        if self._mlflow is None:
            for name, value in HTTP_ENV_DEFAULTS.items():
                os.environ.setdefault(name, value)
            import mlflow
            mlflow.set_tracking_uri(self.uri)
            self._mlflow = mlflow
            self._outer_runs = len(_active_runs(mlflow))  # a host's own active runs (a notebook's), not ours
        return self._mlflow

    def _let_go(self) -> None:
        """After a failure: the runs this agent made active stop being MLflow's active runs, without a call to the
        store (which just failed), so that MLflow's exit handler (``end_run`` at exit) does not try it again. They
        stay RUNNING in the store until a later stage on this host marks them KILLED (:func:`end_orphans`)."""
        del _active_runs(self._mlflow)[self._outer_runs:]

    def value(self, ref: Mapping[str, Any]) -> Any:
        return None if self.error else self._resolve(ref)

    def kill_open_runs(self) -> None:
        """The stage is gone without closing: every run it left open ends KILLED."""
        def work(mlflow: Any) -> None:
            while mlflow.active_run() is not None:
                mlflow.end_run("KILLED")

        if self._mlflow is not None:
            self._attempt(work)

    def _resolve(self, arg: Any) -> Any:
        if isinstance(arg, dict) and "$ref" in arg:
            found = self.results.get(arg["$ref"])
            return found[arg["item"]] if "item" in arg and found is not None else found
        return arg


def serve(calls: Iterable[str], answers: IO[str], agent: Agent) -> None:
    """One stage's session: run its calls until ``close``, answer its questions, end its open runs KILLED if the
    calls stop without ``close``."""
    def answer(reply: dict) -> None:
        answers.write(json.dumps(reply, default=str) + "\n")
        answers.flush()

    for line in calls:
        call = json.loads(line)
        if call["op"] == "value":
            answer({"value": agent.value(call["args"][0]), "error": agent.error})
        elif call["op"] == "close":
            answer({"error": agent.error})
            return
        else:
            agent.run(call)
    agent.kill_open_runs()


def _ignore_stops() -> None:
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)


def main(argv0: str, uri: str) -> None:
    """One stage's agent on stdin / stdout."""
    _ignore_stops()
    logging.raiseExceptions = False  # a log write that fails (a full disk) prints no traceback of its own
    sys.argv[0] = argv0  # MLflow's source tags (name, git commit) describe the stage's script, not this one
    answers = os.fdopen(os.dup(1), "w", encoding="utf-8")
    os.dup2(2, 1)  # whatever MLflow prints goes to stderr, never into the answers
    serve(sys.stdin, answers, Agent(uri))


def server(path: str, idle_s: float) -> None:
    """The agent server on the Unix socket ``path`` (see the module docstring)."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mask = os.umask(0o177)  # the socket: this user only
    try:
        listener.bind(path)
    finally:
        os.umask(mask)
    listener.listen(64)
    bound = os.stat(path).st_ino
    logging.raiseExceptions = False  # a log write that fails (a full disk) prints no traceback of its own
    _import_for_sessions()
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps the sessions
    listener.settimeout(1.0)
    last = time.monotonic()
    while True:
        try:
            conn, _ = listener.accept()
        except TimeoutError:
            if time.monotonic() - last < idle_s:
                continue
            with open(Path(path).with_suffix(".lock"), "a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # no stage is connecting now
                listener.setblocking(False)
                try:
                    conn, _ = listener.accept()  # one that connected meanwhile is served
                except BlockingIOError:
                    listener.close()
                    with contextlib.suppress(OSError):
                        if os.stat(path).st_ino == bound:
                            os.unlink(path)
                    return
                listener.settimeout(1.0)
        last = time.monotonic()
        conn.setblocking(True)
        if os.fork() == 0:
            listener.close()
            _session(conn)  # never returns
        conn.close()


def _import_for_sessions() -> None:
    """What a session's calls import, imported once here before any fork."""
    import mlflow  # noqa: F401
    import mlflow.data.pandas_dataset  # noqa: F401
    import mlflow.pyfunc  # noqa: F401
    import mlflow.store.tracking.sqlalchemy_store  # noqa: F401
    import mlflow.tracking.context.registry  # noqa: F401

    import forcelang.mlflow_model  # noqa: F401
    import forcelang.rawdata.manifest  # noqa: F401


def _session(conn: socket.socket) -> None:
    """A forked session: take on the stage's hello, serve its calls, exit."""
    code = 0
    try:
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # git and other children of MLflow are waited for again
        _ignore_stops()
        reader, writer = conn.makefile("r", encoding="utf-8"), conn.makefile("w", encoding="utf-8")
        hello = json.loads(reader.readline() or "null")
        if hello:
            os.chdir(hello["cwd"])
            os.environ.clear()
            os.environ.update(hello["env"])
            sys.argv[:1] = [hello["argv0"]]
            serve(reader, writer, Agent(hello["uri"], log_failures=True))  # into the server's log
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        os._exit(code)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--server"]:
        server(sys.argv[2], float(sys.argv[3]))
    else:
        main(*sys.argv[1:3])

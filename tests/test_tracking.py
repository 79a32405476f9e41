"""forcelang.tracking against a real MLflow SQLite store: grouping, parent runs, params, tags, metrics, failures.

Stage code runs in this process (``stage_run`` blocks) or, where a fresh interpreter matters, as a tiny script in a
subprocess; the end-to-end test runs a real ``dvc repro`` on a two-stage repo of such scripts.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
import yaml

from forcelang import tracking
from forcelang.tracking import find_repo_root, repo_root, select_params, sqlite_file, stage_run

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
STAGE_SCRIPT = textwrap.dedent('''
    """A tiny pipeline stage: python stage.py NAME [--fail]; writes out_NAME.txt, logs like an evaluation stage."""
    import sys
    from pathlib import Path

    import yaml

    from forcelang.tracking import stage_run

    name = sys.argv[1]
    params = yaml.safe_load(Path("params.yaml").read_text())
    with stage_run(name, params, keys=["data", "MODEL"]) as run:
        out = Path(f"out_{name}.txt")
        out.write_text(name)
        if "--fail" in sys.argv:
            raise RuntimeError("stage failed on purpose")
        run.log_metrics({"n_items": 3})
        run.log_artifact(out)
        with run.nested(f"in_distribution/{name}", params={"setting": "in_distribution"}) as child:
            for split in range(3):
                child.log_metrics({"PhraseSim": 0.5 + 0.1 * split}, step=split)
            child.log_metrics({f"in_distribution.{name}.PhraseSim": 0.6})
''')
DVC_YAML = textwrap.dedent("""
    stages:
      first:
        cmd: python stage.py first
        deps: [stage.py, data/raw]
        params: [MODEL.latent_dim]
        outs: [out_first.txt]
      second:
        cmd: python stage.py second
        deps: [out_first.txt]
        outs: [out_second.txt]
""")


def write_project(root: Path, *, on_error: str = "warn", enabled: bool = True) -> dict:
    """A project folder with params.yaml, the stage script and a two-participant raw folder."""
    params = {
        "data": {"raw_dir": "data/raw"},
        "MODEL": {"latent_dim": 16, "hidden": [8, 4]},
        "tracking": {"enabled": enabled, "experiment": "forcelang", "on_error": on_error},
    }
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    (root / "stage.py").write_text(STAGE_SCRIPT)
    for participant in ("p00", "p01"):
        add_participant(root, participant)
    return params


def add_participant(root: Path, name: str) -> None:
    folder = root / "data" / "raw" / name
    folder.mkdir(parents=True)
    (folder / "trials.csv").write_text(f"trial,phrase\n0,{name}\n")
    (folder / "forces.csv").write_text("trial,t,fx\n0,0.0,1.0\n")


def stage_env(store_uri: str | None = None) -> dict[str, str]:
    """A stage's environment: no DVC or MLflow settings of ours, and this checkout's forcelang importable."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DVC_", "MLFLOW_"))}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(REPO)
    if store_uri:
        env["MLFLOW_TRACKING_URI"] = store_uri
    return env


def client_for(uri: str):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def all_runs(uri: str) -> list:
    client = client_for(uri)
    experiment = client.get_experiment_by_name("forcelang")
    return [] if experiment is None else client.search_runs([experiment.experiment_id], max_results=1000)


def of_kind(runs: list, kind: str) -> list:
    return [r for r in runs if r.data.tags.get(tracking.KIND_TAG) == kind]


def parent_of(runs: list, name: str) -> str:
    """The parent run id of the run called ``name`` (the only one of that name)."""
    [run] = [r for r in runs if r.info.run_name == name]
    return run.data.tags["mlflow.parentRunId"]


@pytest.fixture
def local_store(tmp_path, monkeypatch) -> str:
    """An in-process stage context: cwd = a fresh project, a temp SQLite store, no DVC environment."""
    for name in [k for k in os.environ if k.startswith("DVC_")]:
        monkeypatch.delenv(name)
    uri = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    write_project(tmp_path)
    return uri


def run_stage(name: str, params: dict, **metrics: float) -> None:
    with stage_run(name, params, keys=["MODEL"]) as run:
        run.log_metrics(metrics or {"count": 1})


def test_repo_root_resolves_dvc_temp_experiment_folder_to_the_repo(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    temp_copy = repo / ".dvc" / "tmp" / "exps" / "tmpab12" / "sub"
    temp_copy.mkdir(parents=True)
    (repo / "dvc.yaml").write_text("stages: {}\n")
    (temp_copy.parent / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.delenv("DVC_ROOT", raising=False)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert repo_root(temp_copy) == repo.resolve()
    monkeypatch.setenv("DVC_ROOT", str(temp_copy.parent))
    assert repo_root() == repo.resolve()
    assert tracking.tracking_uri() == f"sqlite:///{repo.resolve() / 'mlflow.db'}?timeout={tracking.SQLITE_TIMEOUT_S}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://team-server:5000")
    assert tracking.tracking_uri() == "http://team-server:5000"


def test_outside_a_project_there_is_no_repo_root_to_find(tmp_path, monkeypatch):
    monkeypatch.delenv("DVC_ROOT", raising=False)
    assert find_repo_root(tmp_path) is None
    assert repo_root(tmp_path) == tmp_path.resolve()  # where a stage run by hand puts its store
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "sub").mkdir()
    assert find_repo_root(tmp_path / "sub") == tmp_path.resolve()
    assert sqlite_file(f"sqlite:///{tmp_path / 'mlflow.db'}?timeout=30") == tmp_path / "mlflow.db"
    assert sqlite_file("sqlite:///mlflow.db") == Path("mlflow.db")
    assert sqlite_file("http://team-server:5000") is None


def test_select_params_flattens_the_stage_sections_to_dotted_keys():
    params = {"DAE_B": {"latent_dim": 16, "hidden": [512, 128]}, "eval": {"loso": {"participants": "all"}}, "x": 1,
              "DAE_Bx": {"latent_dim": 3}}
    assert select_params(params, ["DAE_B", "eval.loso"]) == {
        "DAE_B.latent_dim": "16", "DAE_B.hidden": "[512, 128]", "eval.loso.participants": "all"}
    assert select_params(params, ["x"]) == {"x": "1"}
    assert select_params(params, None)["DAE_Bx.latent_dim"] == "3"
    with pytest.raises(KeyError, match="eval.nope"):
        select_params(params, ["eval.nope"])


@pytest.mark.parametrize("section", [{"on_error": "ignore"}, {"enable": False}])
def test_a_bad_tracking_section_is_refused_before_the_stage_runs(section):
    with pytest.raises(ValueError, match="params.yaml tracking"):
        with stage_run("x", {"tracking": section}):
            pytest.fail("the stage body ran")


def test_disabled_tracking_neither_imports_mlflow_nor_writes_a_store(tmp_path):
    write_project(tmp_path, enabled=False)
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    code = textwrap.dedent("""
        import sys, yaml
        from pathlib import Path
        from forcelang.tracking import stage_run
        with stage_run("x", yaml.safe_load(open("params.yaml")), keys=["MODEL"]) as run:
            run.log_metrics({"a": 1.0})
            run.set_tags({"t": "v"})
            run.log_artifacts("data")
            with run.nested("child") as child:
                child.log_metrics({"b": 2.0}, step=1)
        assert "mlflow" not in sys.modules, "mlflow imported with tracking off"
        try:
            run.log_artifact("missing.txt")
        except FileNotFoundError:
            print("checked")
    """)
    for uri in (f"sqlite:///{tmp_path}/m.db", None):  # an explicit store, and the default <repo>/mlflow.db
        done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=stage_env(uri), capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == "checked"
    assert not (tmp_path / "m.db").exists() and not (tmp_path / "mlflow.db").exists()
    assert not (tmp_path / "mlartifacts").exists()


def test_stages_of_one_configuration_share_a_parent_with_params_tags_metrics_and_artifacts(local_store, tmp_path):
    params = yaml.safe_load(Path("params.yaml").read_text())
    client = client_for(local_store)
    for stage in ("first", "second"):
        with stage_run(stage, params, keys=["MODEL"]) as run:
            parent_status = client.get_run(run._parent_id).info.status
            Path(f"{stage}.txt").write_text(stage)
            run.log_metrics({"count": 2})  # plain name: on the parent as <stage>.count
            run.set_tags({"model": "DAE_B"})
            run.log_artifact(f"{stage}.txt", artifact_path="reports")
            with run.nested(f"in_distribution/{stage}", params={"setting": "in_distribution"}) as child:
                for split in range(4):
                    child.log_metrics({"PhraseSim": split / 10}, step=split)  # per split: stays on the child
                child.log_metrics({f"in_distribution.{stage}.PhraseSim": 0.15})
        assert parent_status == "RUNNING"

    runs = {r.info.run_name: r for r in all_runs(local_store)}
    [parent] = of_kind(runs.values(), "pipeline")
    assert len(runs) == 5 and parent.info.status == "FINISHED"
    assert parent.data.params["MODEL.latent_dim"] == "16" and parent.data.params["data.raw_dir"] == "data/raw"
    assert parent.data.metrics == {"first.count": 2.0, "second.count": 2.0,
                                   "in_distribution.first.PhraseSim": 0.15, "in_distribution.second.PhraseSim": 0.15}
    assert parent.data.tags["data.participants"] == "p00,p01" and parent.data.tags["data.n_participants"] == "2"
    assert len(parent.data.tags["data.fingerprint"]) == 64 and len(parent.data.tags[tracking.CONFIG_TAG]) == 20
    assert "mlflow.parentRunId" not in parent.data.tags
    for stage in ("first", "second"):
        run, child = runs[stage], runs[f"in_distribution/{stage}"]
        assert run.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.data.tags["mlflow.parentRunId"] == run.info.run_id
        assert (run.data.tags[tracking.KIND_TAG], child.data.tags[tracking.KIND_TAG]) == ("stage", "nested")
        assert run.data.tags["dvc.stage"] == stage and run.data.tags["model"] == "DAE_B"
        assert run.data.params == {"MODEL.latent_dim": "16", "MODEL.hidden": "[8, 4]"}
        assert child.data.params == {"setting": "in_distribution"}
        assert run.data.metrics == {"count": 2.0} and child.data.metrics == {
            "PhraseSim": 0.3, f"in_distribution.{stage}.PhraseSim": 0.15}
        history = client.get_metric_history(child.info.run_id, "PhraseSim")
        assert [(m.step, m.value) for m in history] == [(0, 0.0), (1, 0.1), (2, 0.2), (3, 0.3)]
        assert [a.path for a in client.list_artifacts(run.info.run_id, "reports")] == [f"reports/{stage}.txt"]
        local = Path(client.download_artifacts(run.info.run_id, f"reports/{stage}.txt", str(tmp_path)))
        assert local.read_text() == stage
    for r in runs.values():  # MLflow's own context tags, on every run
        assert r.info.status == "FINISHED" and r.data.tags["mlflow.source.type"] == "LOCAL"
        assert r.data.tags["mlflow.source.name"] and r.data.tags["mlflow.user"]
    artifact_root = client.get_experiment_by_name("forcelang").artifact_location
    assert artifact_root == (tmp_path / "store" / "mlartifacts" / "forcelang").as_uri()


def test_a_new_parent_for_a_changed_param_data_set_or_experiment_and_for_a_rerun(local_store, tmp_path, monkeypatch):
    params = yaml.safe_load(Path("params.yaml").read_text())
    run_stage("first", params)
    run_stage("second", params)
    assert parent_of(all_runs(local_store), "first") == parent_of(all_runs(local_store), "second")

    changed = {**params, "MODEL": {**params["MODEL"], "latent_dim": 32}}
    run_stage("first", changed)  # a changed param: a parent of its own, holding the param's new value
    runs = all_runs(local_store)
    assert len(of_kind(runs, "pipeline")) == 2
    [new_parent] = [r for r in of_kind(runs, "pipeline") if r.data.params["MODEL.latent_dim"] == "32"]
    assert {r.info.run_name for r in runs if r.data.tags.get("mlflow.parentRunId") == new_parent.info.run_id} == {
        "first"}

    run_stage("first", changed)  # the same configuration reproduced again (dvc repro -f): a new parent ...
    run_stage("second", changed)  # ... which the next stage joins, not the older one with the same key
    runs = all_runs(local_store)
    parents = sorted(of_kind(runs, "pipeline"), key=lambda r: r.info.start_time)
    assert len(parents) == 3 and parents[2].data.tags[tracking.CONFIG_TAG] == parents[1].data.tags[tracking.CONFIG_TAG]
    children = {p.info.run_id: sorted(r.info.run_name for r in runs
                                      if r.data.tags.get("mlflow.parentRunId") == p.info.run_id) for p in parents}
    assert [children[p.info.run_id] for p in parents] == [["first", "second"], ["first"], ["first", "second"]]

    add_participant(tmp_path, "p02")  # new raw data: a new parent with the new fingerprint
    run_stage("first", changed)
    monkeypatch.setenv("DVC_EXP_NAME", "wide-latent")  # a DVC experiment: its own parent, named after it
    run_stage("first", changed)
    runs = all_runs(local_store)
    parents = sorted(of_kind(runs, "pipeline"), key=lambda r: r.info.start_time)
    assert len(parents) == 5 and len({p.data.tags[tracking.CONFIG_TAG] for p in parents}) == 4
    assert parents[3].data.tags["data.participants"] == "p00,p01,p02"
    assert parents[3].data.tags["data.fingerprint"] != parents[2].data.tags["data.fingerprint"]
    assert parents[4].info.run_name == "wide-latent" and parents[4].data.tags["dvc.exp_name"] == "wide-latent"
    assert all(p.info.status == "FINISHED" for p in parents)


def test_a_stage_that_raises_ends_failed_and_the_error_passes_through(local_store):
    params = yaml.safe_load(Path("params.yaml").read_text())
    error = ZeroDivisionError("the stage's own")
    with pytest.raises(ZeroDivisionError) as raised:
        with stage_run("broken", params, keys=["MODEL"]) as run:
            with run.nested("split-group"):
                raise error
    assert raised.value is error
    statuses = {r.info.run_name: r.info.status for r in all_runs(local_store)}
    assert statuses.pop("broken") == "FAILED" and statuses.pop("split-group") == "FAILED"
    assert list(statuses.values()) == ["FAILED"]  # the parent: a failed stage fails the pipeline run
    run_stage("after", params)  # a later stage of the same configuration (dvc repro --keep-going) joins it ...
    runs = all_runs(local_store)
    [parent] = of_kind(runs, "pipeline")
    assert parent_of(runs, "after") == parent.info.run_id
    assert {r.info.run_name: r.info.status for r in runs}["after"] == "FINISHED"
    assert parent.info.status == "FAILED"  # ... and the parent stays FAILED


def _log_from_worker(run) -> None:
    run.log_metrics({"from_worker": 1.0})


SLEEPING_STAGE = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import yaml
    from forcelang.tracking import stage_run

    with stage_run(sys.argv[1], yaml.safe_load(Path("params.yaml").read_text()), keys=["MODEL"]) as run:
        assert run.run_id  # waits for the agent to have opened the runs
        Path(f"started_{sys.argv[1]}").touch()
        time.sleep(60)
""")


def start_sleeping_stage(root: Path, name: str, uri: str) -> subprocess.Popen:
    """A stage process that opens its runs, says so with a file, and sleeps: for killing."""
    (root / "sleeping.py").write_text(SLEEPING_STAGE)
    proc = subprocess.Popen([sys.executable, "sleeping.py", name], cwd=root, env=stage_env(uri),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    for _ in range(600):
        if (root / f"started_{name}").exists() or proc.poll() is not None:
            break
        time.sleep(0.05)
    assert (root / f"started_{name}").exists(), proc.stderr.read().decode() if proc.poll() is not None else "no start"
    return proc


def statuses(uri: str) -> dict[str, str]:
    return {r.info.run_name: r.info.status for r in all_runs(uri) if r.data.tags.get(tracking.KIND_TAG) == "stage"} | {
        "pipeline": next(r.info.status for r in of_kind(all_runs(uri), "pipeline"))}


def test_sigterm_ends_the_stage_and_its_pipeline_run_killed(local_store, tmp_path):
    proc = start_sleeping_stage(tmp_path, "evaluate", local_store)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) != 0
    assert statuses(local_store) == {"evaluate": "KILLED", "pipeline": "KILLED"}


def test_a_stage_killed_outright_has_its_runs_ended_killed_by_its_agent(local_store, tmp_path):
    proc = start_sleeping_stage(tmp_path, "train", local_store)
    proc.kill()  # SIGKILL to the stage alone: no handler runs in it, its agent sees its input end
    proc.wait(timeout=60)
    for _ in range(600):
        if statuses(local_store) != {"train": "RUNNING", "pipeline": "RUNNING"}:
            break
        time.sleep(0.1)
    assert statuses(local_store) == {"train": "KILLED", "pipeline": "KILLED"}


def test_runs_whose_agent_was_killed_too_are_marked_killed_by_the_next_stage(local_store, tmp_path):
    proc = start_sleeping_stage(tmp_path, "train", local_store)
    agent = int(next(r for r in all_runs(local_store) if r.info.run_name == "train").data.tags[tracking.PID_TAG])
    assert agent != proc.pid  # the runs are the agent's
    os.kill(agent, signal.SIGKILL)  # a crash of the machine, as far as the store can tell
    proc.kill()
    proc.wait(timeout=60)
    for _ in range(600):  # a signal is delivered after os.kill returns
        if not tracking.alive(agent):
            break
        time.sleep(0.05)
    assert statuses(local_store) == {"train": "RUNNING", "pipeline": "RUNNING"}
    run_stage("report", write_project_params(tmp_path))  # the next stage, another process's runs
    # the dead process's pipeline run is KILLED, and stays so when the next stage of its configuration joins it
    assert statuses(local_store) == {"train": "KILLED", "report": "FINISHED", "pipeline": "KILLED"}


def write_project_params(root: Path) -> dict:
    return yaml.safe_load((root / "params.yaml").read_text())


def test_only_the_stage_process_logs_forked_workers_are_silent(local_store):
    params = yaml.safe_load(Path("params.yaml").read_text())
    with stage_run("evaluate", params) as run:
        worker = multiprocessing.get_context("fork").Process(target=_log_from_worker, args=(run,))
        worker.start()
        worker.join(timeout=120)
        assert worker.exitcode == 0
        run.log_metrics({"from_stage": 1.0})
    stage = next(r for r in all_runs(local_store) if r.info.run_name == "evaluate")
    assert stage.data.metrics == {"from_stage": 1.0}


def closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.parametrize("on_error", ["warn", "fail"])
def test_unreachable_store_still_writes_the_stage_outputs(tmp_path, on_error):
    write_project(tmp_path, on_error=on_error)
    done = subprocess.run([sys.executable, "stage.py", "first"], cwd=tmp_path, capture_output=True, text=True,
                          env=stage_env(f"http://127.0.0.1:{closed_port()}"), timeout=120)
    assert (tmp_path / "out_first.txt").read_text() == "first"
    messages = [line for line in done.stderr.splitlines() if "MLflow tracking failed" in line]
    if on_error == "warn":
        assert done.returncode == 0, done.stderr
        assert len(messages) == 1 and messages[0].startswith("forcelang.tracking: "), done.stderr
    else:
        assert done.returncode != 0
        assert len(messages) == 1 and messages[0].startswith("forcelang.tracking.TrackingError: "), done.stderr


def test_unreachable_store_never_hides_the_stages_own_error(tmp_path):
    write_project(tmp_path, on_error="fail")
    done = subprocess.run([sys.executable, "stage.py", "first", "--fail"], cwd=tmp_path, capture_output=True,
                          text=True, env=stage_env(f"http://127.0.0.1:{closed_port()}"), timeout=120)
    assert done.returncode != 0
    assert done.stderr.strip().splitlines()[-1] == "RuntimeError: stage failed on purpose"
    assert "TrackingError" not in done.stderr


@pytest.mark.slow
def test_dvc_repro_logs_one_parent_per_configuration_with_a_run_per_executed_stage(tmp_path):
    write_project(tmp_path)
    (tmp_path / "dvc.yaml").write_text(DVC_YAML)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    env = stage_env()  # no MLFLOW_TRACKING_URI: the default store <repo>/mlflow.db

    def run(*cmd: str) -> subprocess.CompletedProcess:
        done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        return done

    run("git", "init", "-q")
    run(str(BIN / "dvc"), "init", "-q")
    (tmp_path / ".gitignore").write_text("mlflow.db\nmlartifacts/\nout_*.txt\n")
    run(*git, "add", "-A")
    run(*git, "commit", "-qm", "init")
    commit = run("git", "rev-parse", "HEAD").stdout.strip()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"

    run(str(BIN / "dvc"), "repro")
    runs = all_runs(uri)
    [parent] = of_kind(runs, "pipeline")
    assert len(runs) == 5 and {r.info.run_name for r in of_kind(runs, "stage")} == {"first", "second"}
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in of_kind(runs, "stage"))
    assert parent.info.status == "FINISHED" and parent.data.tags["data.participants"] == "p00,p01"
    for r in runs:  # the git commit as MLflow's start_run records it from the stage's script
        assert r.data.tags["mlflow.source.git.commit"] == commit
        assert r.data.tags["mlflow.source.name"] == "stage.py"
    assert parent.data.metrics["in_distribution.second.PhraseSim"] == 0.6
    assert parent.data.metrics["first.n_items"] == parent.data.metrics["second.n_items"] == 3
    assert (tmp_path / "mlartifacts" / "forcelang").is_dir()

    run(str(BIN / "dvc"), "repro")  # everything cached: nothing new logged
    assert len(all_runs(uri)) == 5

    params = yaml.safe_load((tmp_path / "params.yaml").read_text())
    params["MODEL"]["latent_dim"] = 32
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    run(str(BIN / "dvc"), "repro")  # only `first` reads MODEL.latent_dim; `second` is cached on its output
    new = [r for r in all_runs(uri) if r.info.run_id not in {x.info.run_id for x in runs}]
    [new_parent] = of_kind(new, "pipeline")
    assert new_parent.data.params["MODEL.latent_dim"] == "32"
    assert sorted(r.info.run_name for r in new) == sorted(["in_distribution/first", "first", new_parent.info.run_name])

    run(str(BIN / "dvc"), "repro", "-f")  # the same configuration forced again: a third parent with both stages
    newest = [r for r in all_runs(uri) if r.info.run_id not in {x.info.run_id for x in runs + new}]
    [third] = of_kind(newest, "pipeline")
    assert third.data.tags[tracking.CONFIG_TAG] == new_parent.data.tags[tracking.CONFIG_TAG]
    assert {r.info.run_name for r in of_kind(newest, "stage")} == {"first", "second"}
    assert all(r.data.tags["mlflow.parentRunId"] == third.info.run_id for r in of_kind(newest, "stage"))


def test_the_pipeline_and_the_train_and_evaluate_runs_log_the_raw_data_as_their_dataset(local_store, tmp_path):
    """The UI's Dataset column: name, digest (the data fingerprint), source (the raw folder as the project names it,
    no machine path) and the trials' schema, on the pipeline run (context pipeline) and on the stages that fit
    (training, evaluation); another raw folder is another dataset."""
    params = yaml.safe_load(Path("params.yaml").read_text())
    for stage, context in (("ingest", None), ("train@M", "training"), ("evaluate@S-M", "evaluation")):
        with stage_run(stage, params, keys=["MODEL"], dataset=context) as run:
            run.log_metrics({"count": 1})
    add_participant(tmp_path, "p02")
    with stage_run("train@M", params, keys=["MODEL"], dataset="training"):
        pass

    client = client_for(local_store)
    runs = all_runs(local_store)
    first, second = sorted(of_kind(runs, "pipeline"), key=lambda r: r.info.start_time)
    fingerprint = first.data.tags["data.fingerprint"]

    def inputs(run) -> list[tuple[str, str, str, str]]:
        found = client.get_run(run.info.run_id).inputs.dataset_inputs
        return [(d.dataset.name, d.dataset.digest, d.dataset.source, {t.key: t.value for t in d.tags}.get(
            "mlflow.data.context", "")) for d in found]

    source = json.dumps({"uri": "data/raw"})
    assert inputs(first) == [("data/raw (2 participants)", fingerprint[:16], source, "pipeline")]
    assert str(tmp_path) not in json.dumps(inputs(first))
    by_name = {r.info.run_name: r for r in runs if r.data.tags.get("mlflow.parentRunId") == first.info.run_id}
    assert inputs(by_name["ingest"]) == []
    assert inputs(by_name["train@M"]) == [("data/raw (2 participants)", fingerprint[:16], source, "training")]
    assert inputs(by_name["evaluate@S-M"])[0][3] == "evaluation"
    schema = json.loads(client.get_run(first.info.run_id).inputs.dataset_inputs[0].dataset.schema)
    assert [c["name"] for c in schema["mlflow_colspec"]] == ["trial", "phrase", "participant"]
    [(name, digest, _, _)] = inputs(second)
    assert name == "data/raw (3 participants)" and digest == second.data.tags["data.fingerprint"][:16] != fingerprint[:16]


def test_log_translator_logs_nothing_when_mlflow_models_log_is_off_and_checks_its_section(local_store, tmp_path):
    """``mlflow_models.log: false``: no MLflow model (the train stage then logs the folder as plain artifacts); a
    section without its three keys is named. Logging and registering a real model: tests/test_mlflow_model.py."""
    params = yaml.safe_load(Path("params.yaml").read_text())
    folder = tmp_path / "models" / "M"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    with stage_run("train@M", params, keys=["MODEL"]) as run:
        off = {"log": False, "register": True, "encoder": "reference"}
        assert run.log_translator(folder, model="M", params={**params, "mlflow_models": off},
                                  norm_stats=tmp_path / "absent.csv") is None
        with pytest.raises(ValueError, match="mlflow_models: expected log, register and encoder"):
            run.log_translator(folder, model="M", params={**params, "mlflow_models": {"log": True}},
                               norm_stats=tmp_path / "absent.csv")
        with pytest.raises(FileNotFoundError, match="holds no trained model"):
            run.log_translator(tmp_path, model="M", params={**params, "mlflow_models": off}, norm_stats="x")
    [train] = [r for r in all_runs(local_store) if r.info.run_name == "train@M"]
    assert "forcelang.model_uri" not in train.data.tags
    assert client_for(local_store).search_logged_models([train.info.experiment_id]) == []


def run_stage_script(root: Path, name: str, uri: str, tmpdir: Path) -> subprocess.CompletedProcess:
    env = {**stage_env(uri), "TMPDIR": str(tmpdir)}
    return subprocess.run([sys.executable, "stage.py", name], cwd=root, env=env, capture_output=True, text=True,
                          timeout=120)


@pytest.fixture
def short_tmpdir():
    """A temporary directory with a short path (a Unix socket's path has at most 107 bytes)."""
    folder = Path(tempfile.mkdtemp(prefix="fl-", dir="/tmp"))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def test_stages_share_one_agent_server_on_a_private_socket_and_log_as_themselves(tmp_path, short_tmpdir):
    """Two stage processes, one agent server: its socket is the user's alone, each stage's runs carry the stage's
    script and a session process of their own, and the stages import no mlflow."""
    write_project(tmp_path)
    uri, tmpdir = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}", short_tmpdir
    (tmp_path / "store").mkdir()
    for name in ("first", "second"):
        done = run_stage_script(tmp_path, name, uri, tmpdir)
        assert done.returncode == 0, done.stderr
    folder = tmpdir / f"forcelang-{os.getuid()}"
    [sock] = folder.glob("agent-*.sock")
    assert stat.S_ISSOCK(sock.stat().st_mode) and stat.S_IMODE(sock.stat().st_mode) == 0o600
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    runs = {r.info.run_name: r for r in all_runs(uri)}
    assert {"first", "second", "in_distribution/first", "in_distribution/second"} <= set(runs)
    for name in ("first", "second"):
        assert runs[name].info.status == "FINISHED" and runs[name].data.metrics == {"n_items": 3.0}
        assert runs[name].data.tags["mlflow.source.name"] == "stage.py"  # as the stage was started
    assert runs["first"].data.tags[tracking.PID_TAG] != runs["second"].data.tags[tracking.PID_TAG]
    code = "import sys, runpy; sys.argv = ['stage.py', 'third']; runpy.run_path('stage.py'); print('mlflow' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**stage_env(uri), "TMPDIR": str(tmpdir)})
    assert done.stdout.strip() == "False", done.stderr
    assert runs_named(uri, "third")


def runs_named(uri: str, name: str) -> list:
    return [r for r in all_runs(uri) if r.info.run_name == name]


@pytest.mark.parametrize("folder", ["shared", "too long"])
def test_without_a_private_folder_a_stage_starts_an_agent_of_its_own(tmp_path, short_tmpdir, folder):
    """A folder that others may write is no place for the server's socket, nor one whose path is too long for a
    socket's: the stage's own agent logs instead."""
    write_project(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    tmpdir = short_tmpdir if folder == "shared" else short_tmpdir / ("d" * 100)
    private = tmpdir / f"forcelang-{os.getuid()}"
    private.mkdir(parents=True, mode=0o700)
    if folder == "shared":
        private.chmod(0o777)
    done = run_stage_script(tmp_path, "first", uri, tmpdir)
    assert done.returncode == 0, done.stderr
    assert list(private.iterdir()) == []
    [run] = runs_named(uri, "first")
    assert run.info.status == "FINISHED" and run.data.metrics == {"n_items": 3.0}


def test_the_agent_server_leaves_when_idle_and_removes_its_socket(tmp_path):
    folder = tmp_path / "server"
    folder.mkdir(mode=0o700)
    path = folder / "agent-test.sock"
    server = subprocess.Popen([sys.executable, "-m", "forcelang.tracking_agent", "--server", str(path), "0.5"],
                              env=stage_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert server.wait(timeout=120) == 0, server.stderr.read()
    assert not path.exists()


#: A stage's ``sitecustomize`` in the tests below: its SQLite store fails as ``FORCELANG_TEST_STORE`` says, read when
#: each statement runs (so that one agent server serves stages of either kind): ``readonly`` opens every connection
#: with ``PRAGMA query_only`` (SQLite's own "attempt to write a readonly database", as a store chmod 444 gives),
#: ``full`` fails the first metric written with SQLite's "database or disk is full" (a disk that fills during logging).
STORE_FAULTS = textwrap.dedent('''
    import os
    import re
    import sqlite3
    import sqlite3.dbapi2

    _connect = sqlite3.connect


    def _check(sql):
        if os.environ.get("FORCELANG_TEST_STORE") == "full" and re.match(r"\\s*INSERT INTO metrics\\b", sql):
            raise sqlite3.OperationalError("database or disk is full")


    class _Cursor(sqlite3.Cursor):
        def execute(self, sql, *args):
            _check(sql)
            return super().execute(sql, *args)

        def executemany(self, sql, *args):
            _check(sql)
            return super().executemany(sql, *args)


    class _Connection(sqlite3.Connection):
        def cursor(self, factory=_Cursor):
            return super().cursor(factory)


    def connect(*args, **kwargs):
        kwargs.setdefault("factory", _Connection)
        connection = _connect(*args, **kwargs)
        if os.environ.get("FORCELANG_TEST_STORE") == "readonly":
            connection.execute("PRAGMA query_only = 1")
        return connection


    sqlite3.connect = sqlite3.dbapi2.connect = connect
''')
IN_THE_STAGE = ("import mlflow, runpy, sys; sys.argv = ['stage.py', 'first']; "  # a stage that uses MLflow itself
                "runpy.run_path('stage.py', run_name='__main__')")


@pytest.mark.parametrize("agent", ["agent server", "own agent", "in the stage"])
@pytest.mark.parametrize("fault, cause", [("readonly", "attempt to write a readonly database"),
                                          ("full", "database or disk is full")])
def test_a_failing_store_is_one_warning_line_naming_its_cause(tmp_path, short_tmpdir, agent, fault, cause):
    """A read-only store or a full disk: the stage's stderr is one warning line, naming the cause SQLite gives, and
    no traceback, whichever process talks to MLflow; the agent server keeps MLflow's own account in its log."""
    write_project(tmp_path)
    uri = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    (tmp_path / "store").mkdir()
    client_for(uri).search_experiments()  # the store exists, tables and all, before it fails
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(STORE_FAULTS)
    tmpdir = short_tmpdir / ("d" * 100) if agent == "own agent" else short_tmpdir  # too long for a socket's path
    tmpdir.mkdir(exist_ok=True)
    env = {**stage_env(uri), "PYTHONPATH": f"{hook}{os.pathsep}{REPO}", "FORCELANG_TEST_STORE": fault,
           "TMPDIR": str(tmpdir)}
    command = ["-c", IN_THE_STAGE] if agent == "in the stage" else ["stage.py", "first"]
    done = subprocess.run([sys.executable, *command], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "out_first.txt").read_text() == "first"
    [line] = done.stderr.splitlines()
    assert line.startswith("forcelang.tracking: MLflow tracking failed") and cause in line, line
    assert "autoflush" not in line and "(tracking.on_error: warn)" in line
    logs = list((tmpdir / f"forcelang-{os.getuid()}").glob("agent-*.log"))
    if agent == "agent server":
        assert cause in logs[0].read_text() and "Traceback" in logs[0].read_text()
    else:
        assert logs == []
    if fault == "full":  # the runs opened before the disk filled are left as they were, not ended at exit
        assert {r.info.run_name: r.info.status for r in all_runs(uri)}["first"] == "RUNNING"


def test_a_tracking_failure_names_the_root_of_its_chain():
    """MLflow wraps SQLAlchemy's error, which wraps the driver's: the message is the driver's, or an OSError's."""
    import sqlite3

    import sqlalchemy.exc
    from mlflow.exceptions import MlflowException

    def chained(inner: BaseException) -> MlflowException:
        try:
            try:
                raise inner
            except BaseException as err:
                raise MlflowException(message=err) from err
        except MlflowException as outer:
            return outer

    database = sqlalchemy.exc.OperationalError("INSERT INTO runs ...", {}, sqlite3.OperationalError(
        "attempt to write a readonly database"))
    database.args = ("(raised as a result of Query-invoked autoflush; consider using a session.no_autoflush "
                     "block)\n" + str(database),)
    line = tracking.failure(chained(database), "sqlite:////x/mlflow.db")
    assert line == ("MLflow tracking failed (store sqlite:////x/mlflow.db): OperationalError: attempt to write a "
                    "readonly database")
    disk = OSError(28, "No space left on device")
    assert tracking.failure(chained(disk), "sqlite:///m.db").endswith("OSError: [Errno 28] No space left on device")
    assert tracking.failure(RuntimeError("plain\nsecond line"), "http://u:p@host").endswith(
        "(store http://***@host): RuntimeError: plain")

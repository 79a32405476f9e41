"""forcelang.tracking against a real MLflow SQLite store: grouping, params, tags, metrics, artifacts, failures.

The end-to-end test runs a real ``dvc repro`` in a temporary DVC repo whose two stages are tiny scripts calling
``stage_run``, so it does not depend on the project's own stages.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from forcelang import tracking
from forcelang.tracking import repo_root, select_params, stage_run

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
        "embed": {"sbert_model": "embed-model"},
        "metrics": {"sbert_model": "metric-model"},
        "MODEL": {"latent_dim": 16, "hidden": [8, 4]},
        "tracking": {"enabled": enabled, "experiment": "forcelang", "on_error": on_error},
    }
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    (root / "stage.py").write_text(STAGE_SCRIPT)
    for participant in ("p00", "p01"):
        folder = root / "data" / "raw" / participant
        folder.mkdir(parents=True)
        (folder / "trials.csv").write_text(f"trial,phrase\n0,{participant}\n")
    return params


def stage_env(store_uri: str | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DVC_", "MLFLOW_"))}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    if store_uri:
        env["MLFLOW_TRACKING_URI"] = store_uri
    return env


def client_for(uri: str):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def all_runs(uri: str) -> list:
    client = client_for(uri)
    experiment = client.get_experiment_by_name("forcelang")
    return [] if experiment is None else client.search_runs([experiment.experiment_id])


@pytest.fixture
def local_store(tmp_path, monkeypatch) -> str:
    """An in-process stage context: cwd = a fresh project, a temp SQLite store, no DVC environment."""
    for name in [k for k in os.environ if k.startswith("DVC_")]:
        monkeypatch.delenv(name)
    for name, value in tracking.HTTP_ENV_DEFAULTS.items():
        monkeypatch.setenv(name, value)
    uri = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    write_project(tmp_path)
    return uri


def test_repo_root_resolves_dvc_temp_experiment_folder_to_the_repo(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    temp_copy = repo / ".dvc" / "tmp" / "exps" / "tmpab12" / "sub"
    temp_copy.mkdir(parents=True)
    (repo / "dvc.yaml").write_text("stages: {}\n")
    (temp_copy.parent / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.delenv("DVC_ROOT", raising=False)
    assert repo_root(temp_copy) == repo.resolve()
    monkeypatch.setenv("DVC_ROOT", str(temp_copy.parent))
    assert repo_root() == repo.resolve()
    assert tracking.default_tracking_uri(repo) == f"sqlite:///{repo / 'mlflow.db'}?timeout={tracking.SQLITE_TIMEOUT_S}"
    assert tracking.artifact_location(f"sqlite:///{repo}/mlflow.db?timeout=3", "forcelang") == (
        (repo / "mlartifacts" / "forcelang").as_uri())


def test_select_params_flattens_the_stage_sections_to_dotted_keys():
    params = {"DAE_B": {"latent_dim": 16, "hidden": [512, 128]}, "eval": {"loso": {"participants": "all"}}, "x": 1}
    assert select_params(params, ["DAE_B", "eval.loso"]) == {
        "DAE_B.latent_dim": "16", "DAE_B.hidden": "[512, 128]", "eval.loso.participants": "all"}
    assert select_params(params, None)["x"] == "1"
    with pytest.raises(KeyError, match="eval.nope"):
        select_params(params, ["eval.nope"])


def test_bad_tracking_section_names_the_key():
    with pytest.raises(ValueError, match="tracking.on_error"):
        with stage_run("x", {"tracking": {"on_error": "ignore"}}):
            pass


def test_disabled_tracking_neither_imports_mlflow_nor_writes_a_store(tmp_path):
    write_project(tmp_path, enabled=False)
    code = textwrap.dedent("""
        import sys, yaml
        from forcelang.tracking import stage_run
        with stage_run("x", yaml.safe_load(open("params.yaml")), keys=["MODEL"]) as run:
            run.log_metrics({"a": 1.0})
            with run.nested("child") as child:
                child.log_metrics({"b": 2.0}, step=1)
        assert "mlflow" not in sys.modules, "mlflow imported with tracking off"
    """)
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=stage_env(f"sqlite:///{tmp_path}/m.db"),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert not (tmp_path / "m.db").exists()


def test_stages_of_one_invocation_share_a_parent_with_params_tags_metrics_and_artifacts(local_store, tmp_path):
    params = yaml.safe_load(Path("params.yaml").read_text())
    for stage in ("first", "second"):
        with stage_run(stage, params, keys=["MODEL"]) as run:
            Path(f"{stage}.txt").write_text(stage)
            run.log_metrics({"count": 2})  # plain name: on the parent as <stage>.count
            run.log_artifact(f"{stage}.txt", artifact_path="reports")
            with run.nested(f"in_distribution/{stage}", params={"setting": "in_distribution"}) as child:
                for split in range(4):
                    child.log_metrics({"PhraseSim": split / 10}, step=split)  # per split: stays on the child
                child.log_metrics({f"in_distribution.{stage}.PhraseSim": 0.15})

    runs = {r.info.run_name: r for r in all_runs(local_store)}
    parents = [r for r in runs.values() if r.data.tags[tracking.KIND_TAG] == "pipeline"]
    assert len(parents) == 1 and len(runs) == 5
    parent = parents[0]
    assert parent.info.status == "FINISHED" and parent.data.params["MODEL.latent_dim"] == "16"
    assert parent.data.metrics == {"first.count": 2.0, "second.count": 2.0,
                                   "in_distribution.first.PhraseSim": 0.15, "in_distribution.second.PhraseSim": 0.15}
    client = client_for(local_store)
    for stage in ("first", "second"):
        run, child = runs[stage], runs[f"in_distribution/{stage}"]
        assert run.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.data.tags["mlflow.parentRunId"] == run.info.run_id
        assert run.data.params == {"MODEL.latent_dim": "16", "MODEL.hidden": "[8, 4]"}
        assert run.data.metrics == {"count": 2.0} and child.data.metrics == {
            "PhraseSim": 0.3, f"in_distribution.{stage}.PhraseSim": 0.15}
        assert child.data.params == {**run.data.params, "setting": "in_distribution"}
        for r in (run, child):
            assert r.info.status == "FINISHED"
            assert r.data.tags["dvc.stage"] == stage
            assert r.data.tags["sbert.embed_model"] == "embed-model"
            assert r.data.tags["sbert.metrics_model"] == "metric-model"
            assert r.data.tags["data.participants"] == "p00,p01"
            assert len(r.data.tags["data.fingerprint"]) == 64
        history = client.get_metric_history(child.info.run_id, "PhraseSim")
        assert [(m.step, m.value) for m in history] == [(0, 0.0), (1, 0.1), (2, 0.2), (3, 0.3)]
        assert [a.path for a in client.list_artifacts(run.info.run_id, "reports")] == [f"reports/{stage}.txt"]
        local = Path(client.download_artifacts(run.info.run_id, f"reports/{stage}.txt", str(tmp_path)))
        assert local.read_text() == stage
    artifact_root = client.get_experiment_by_name("forcelang").artifact_location
    assert artifact_root == (tmp_path / "store" / "mlartifacts" / "forcelang").as_uri()


def test_a_stage_that_raises_ends_failed_and_the_error_passes_through(local_store):
    params = yaml.safe_load(Path("params.yaml").read_text())
    with pytest.raises(ZeroDivisionError):
        with stage_run("broken", params, keys=["MODEL"]) as run:
            with run.nested("split-group"):
                1 / 0
    runs = {r.info.run_name: r.info.status for r in all_runs(local_store)}
    assert runs.pop("broken") == "FAILED" and runs.pop("split-group") == "FAILED"
    assert list(runs.values()) == ["FAILED"]  # the parent: a failed stage fails the pipeline run
    with stage_run("after", params) as run:  # same invocation (dvc repro --keep-going): parent stays FAILED
        run.log_metrics({"ok": 1})
    statuses = {r.info.run_name: r.info.status for r in all_runs(local_store)}
    assert statuses["after"] == "FINISHED" and sorted(statuses.values()).count("FAILED") == 3
    with pytest.raises(SystemExit):
        with stage_run("exits", params):
            sys.exit(0)
    assert {r.info.run_name: r.info.status for r in all_runs(local_store)}["exits"] == "FINISHED"


def _log_from_worker(run) -> None:
    run.log_metrics({"from_worker": 1.0})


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
        assert len(messages) == 1 and messages[0].startswith("forcelang.tracking: ")
    else:
        assert done.returncode != 0
        assert len(messages) == 1 and messages[0].startswith("forcelang.tracking.TrackingError: ")


@pytest.mark.slow
def test_dvc_repro_logs_one_parent_per_invocation_with_a_run_per_executed_stage(tmp_path):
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
    by_kind = {kind: [r for r in runs if r.data.tags[tracking.KIND_TAG] == kind] for kind in ("pipeline", "stage")}
    assert len(by_kind["pipeline"]) == 1 and len(runs) == 5
    parent = by_kind["pipeline"][0]
    assert {r.info.run_name for r in by_kind["stage"]} == {"first", "second"}
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in by_kind["stage"])
    assert parent.info.status == "FINISHED"
    for r in runs:
        assert r.data.tags["git.commit"] == commit and r.data.tags["git.dirty"] in ("true", "false")
        assert r.data.tags["data.participants"] == "p00,p01"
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
    new_parent = [r for r in new if r.data.tags[tracking.KIND_TAG] == "pipeline"]
    assert len(new_parent) == 1 and new_parent[0].data.params["MODEL.latent_dim"] == "32"
    assert sorted(r.info.run_name for r in new) == sorted(["in_distribution/first", "first", new_parent[0].info.run_name])

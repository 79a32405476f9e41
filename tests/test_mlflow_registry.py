"""The registry of the translators (``forcelang/mlflow_model.py``, ``StageRun.log_translator``): which version
``@paper`` names, what a version's tags and description say, that identical fits map to one version, and that a
logged model names no path of the machine and pins versions PyPI holds.

The project: a git repository holding the repository's params.yaml (packaged encoder, tracking on into a temp SQLite
store) and two small participants in ``data/raw``, all committed; cwd there, no DVC environment. Its translator is
an SVM_KNN fitted once on a small synthetic study; a DVC experiment is ``DVC_EXP_NAME`` in the environment with an
edited params.yaml, as ``dvc exp run -n NAME -S ...`` runs a stage; ``stage_project`` adds what the train stage reads,
to fit every declared model. Tests of the whole pipeline: tests/test_mlflow_model.py.
"""

from __future__ import annotations

import copy
import os
import shutil
import socket
import subprocess
import sys
import urllib.parse
from pathlib import Path

import pytest
import yaml

from forcelang import mlflow_model
from forcelang.tracking import _origin, stage_run
from conftest import repo_params, synthetic_study, valid_rows, write_participant

MODEL, NAME = "SVM_KNN", "forcelang-SVM_KNN"
GIT = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory) -> Path:
    """An SVM_KNN model folder (``config.json`` + ``.skops``), fitted once for the module."""
    from forcelang.models import make_model, phrase_vectors, save_model

    params = repo_params()
    impulse, phrases = synthetic_study(repeats=1)
    vectors = phrase_vectors(params, MODEL, phrases, "unused")
    model = make_model(params, MODEL, phrase_vectors=vectors).fit(impulse, phrases)
    return save_model(model, tmp_path_factory.mktemp("fitted") / MODEL)


def git(*args: str, cwd: Path) -> str:
    return subprocess.run([*GIT, *args], cwd=cwd, check=True, capture_output=True, text=True).stdout


@pytest.fixture
def project(tmp_path, monkeypatch, fitted) -> dict:
    """The committed project (module docstring); returns its params."""
    import shutil

    for name in [k for k in os.environ if k.startswith(("DVC_", "MLFLOW_"))]:
        monkeypatch.delenv(name)
    root = tmp_path / "project"
    params = repo_params()
    params["tracking"]["enabled"] = True
    root.mkdir()
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    for participant in ("p00", "p01"):
        write_participant(root / "data" / "raw" / participant, *valid_rows())
    (root / "norm_stats.csv").write_text("participant,scale\np00,2.0\np01,3.0\n")
    shutil.copytree(fitted, root / "models" / MODEL)
    (root / ".gitignore").write_text("models/\nnorm_stats.csv\n")
    git("init", "-q", cwd=root)
    git("add", "-A", cwd=root)
    git("commit", "-qm", "project", cwd=root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}")
    monkeypatch.chdir(root)
    return params


def train(params: dict) -> dict:
    """What ``train@SVM_KNN`` logs and registers, with ``params`` as the workspace's params.yaml."""
    Path("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    with stage_run(f"train@{MODEL}", params, keys=[MODEL, "train", "binary"]) as run:
        return run.log_translator(Path("models") / MODEL, model=MODEL, params=params, norm_stats="norm_stats.csv")


def registry():
    from mlflow import MlflowClient

    uri = os.environ["MLFLOW_TRACKING_URI"]
    return MlflowClient(tracking_uri=uri, registry_uri=uri)


def versions(client) -> dict[str, object]:
    return {str(v.version): v for v in client.search_model_versions(f"name = '{NAME}'")}


def experiment(params: dict, monkeypatch, name: str = "sigma-half") -> dict:
    """``params`` as ``dvc exp run -n NAME -S translate.sigma=0.5`` runs the stage (a served setting: the same weights
    make another model)."""
    monkeypatch.setenv("DVC_EXP_NAME", name)
    edited = copy.deepcopy(params)
    edited["translate"]["sigma"] = 0.5
    return edited


def test_a_pipeline_run_names_its_version_paper_and_an_experiment_registers_beside_it(project, monkeypatch):
    client = registry()
    baseline = train(project)
    assert baseline["version"] == 1 and baseline["new"] and baseline["alias"] == "paper"

    edited = experiment(project, monkeypatch)
    trial = train(edited)
    assert trial["version"] == 2 and trial["new"] and trial["alias"] is None
    assert str(client.get_model_version_by_alias(NAME, "paper").version) == "1"  # the experiment left it
    found = versions(client)
    assert sorted(found) == ["1", "2"]
    one, two = found["1"], found["2"]
    assert "dvc.exp_name" not in one.tags and two.tags["dvc.exp_name"] == "sigma-half"
    assert one.description == f"{MODEL}, pipeline run on data/raw with the committed params (the faithful default)"
    assert two.description == f"{MODEL}, DVC experiment sigma-half"
    assert one.tags["forcelang.config_key"] == mlflow_model.config_key(project, MODEL)
    assert two.tags["forcelang.config_key"] == mlflow_model.config_key(edited, MODEL) != one.tags[
        "forcelang.config_key"]
    assert one.tags["forcelang.config_key"].startswith(f"{MODEL}-") and len(one.tags["forcelang.config_key"]) == 20
    assert yaml.safe_load(two.tags["params"])["translate"]["sigma"] == 0.5

    uri = os.environ["MLFLOW_TRACKING_URI"]
    paper = mlflow_model.load_language(f"models:/{NAME}@paper", tracking_uri=uri)
    latest = mlflow_model.load_language(f"models:/{NAME}/latest", tracking_uri=uri)
    assert paper.params["translate"] == project["translate"]  # the baseline's model, not the experiment's
    assert latest.params["translate"]["sigma"] == 0.5
    [train_run] = [r for r in client.search_runs([client.get_experiment_by_name("forcelang").experiment_id],
                                                 "tags.`dvc.stage` = 'train@SVM_KNN'")
                   if r.data.tags.get("forcelang.model_version") == "1"]
    assert train_run.data.tags["forcelang.model_alias"] == "paper"


def test_identical_files_map_to_their_version_whichever_is_newest_and_paper_stays(project, monkeypatch):
    client = registry()
    train(project)
    edited = experiment(project, monkeypatch)
    train(edited)
    monkeypatch.delenv("DVC_EXP_NAME")
    again = train(project)  # the baseline once more (dvc repro -f): the files of version 1, version 2 the newest
    assert again == {**again, "version": 1, "new": False, "alias": "paper"}
    monkeypatch.setenv("DVC_EXP_NAME", "sigma-half-again")
    rerun = train(edited)  # the experiment's files once more, under another experiment name
    assert rerun["version"] == 2 and not rerun["new"] and rerun["alias"] is None
    assert sorted(versions(client)) == ["1", "2"]
    assert str(client.get_model_version_by_alias(NAME, "paper").version) == "1"


def test_an_uncommitted_params_edit_or_other_data_registers_without_moving_paper(project, monkeypatch):
    client = registry()
    train(project)
    edited = copy.deepcopy(project)
    edited["translate"]["sigma"] = 0.5  # edited in the workspace, not committed, then `dvc repro`
    trial = train(edited)
    assert trial["version"] == 2 and trial["alias"] is None
    assert versions(client)["2"].description == (f"{MODEL}, pipeline run on data/raw, params differ from params.yaml "
                                                 "at git HEAD in translate")
    git("commit", "-qam", "sigma 0.5", cwd=Path.cwd())  # committed: the project's default now
    committed = train(edited)
    assert committed == {**committed, "version": 2, "new": False, "alias": "paper"}
    assert str(client.get_model_version_by_alias(NAME, "paper").version) == "2"


def origin_of(params) -> mlflow_model.Origin:
    """The origin the train stage reads (its fields, sent to the tracking agent), as an Origin."""
    return mlflow_model.Origin(**_origin(params))


def test_the_rule_of_paper(project, monkeypatch):
    """:func:`mlflow_model.paper_check` on each way a run can differ from the faithful default, and the
    :class:`Origin` the train stage reads from git and the environment."""
    params = project
    origin = origin_of(params)
    assert origin == mlflow_model.Origin(committed_params=params, data_committed=True)
    assert mlflow_model.paper_check(params, MODEL, origin) is None
    other = copy.deepcopy(params)
    other["DAE_B"]["lr"] = 0.5  # another model's section: not what makes SVM_KNN
    assert mlflow_model.paper_check(other, MODEL, origin) is None
    other["data"]["raw_dir"] = "data/simulated"
    assert mlflow_model.paper_check(other, MODEL, origin) == "pipeline run on data/simulated"
    assert mlflow_model.paper_check(params, MODEL, mlflow_model.Origin()) == (
        "pipeline run on data/raw with uncommitted changes there")

    (Path("data/raw/p00/trials.csv")).write_text("procedure,trial,phrase,modifier,direction\n")
    assert not origin_of(params).data_committed
    git("checkout", "--", "data/raw", cwd=Path.cwd())
    write_participant("data/raw/p02", *valid_rows())  # a participant added, untracked
    assert not origin_of(params).data_committed
    git("clean", "-qfd", "data/raw", cwd=Path.cwd())
    assert origin_of(params).data_committed

    monkeypatch.setenv("DVC_EXP_NAME", "quick")
    assert origin_of(params) == mlflow_model.Origin(exp_name="quick")
    assert mlflow_model.paper_check(params, MODEL, origin_of(params)) == "DVC experiment quick"
    monkeypatch.setenv("DVC_EXP_NAME", "")  # set but empty: not an experiment
    assert origin_of(params).exp_name is None
    monkeypatch.delenv("DVC_EXP_NAME")

    import shutil

    shutil.rmtree(".git")  # outside a git repository nothing can be compared: no @paper
    origin = origin_of(params)
    assert origin.committed_params is None and not origin.data_committed
    assert mlflow_model.paper_check(params, MODEL, origin) is not None


def test_the_logged_model_names_no_machine_path_and_pins_versions_pypi_holds(project, tmp_path):
    """MLmodel: the code file by its name and each artifact by its path inside the model, where MLflow would record
    the absolute paths it logged them from (loading reads only the file name and the paths inside). One absolute
    path stays: ``artifact_path``, the logged model's location in the store (``file://.../mlartifacts/...`` for a
    local store), which MLflow writes from the store, not from the machine's files. requirements.txt: no local
    version label (``torch==2.13.0``, not ``+cpu``)."""
    logged = train(project)
    client = registry()
    model = client.get_logged_model(logged["model_uri"].removeprefix("models:/"))
    local = Path(urllib.parse.urlparse(model.artifact_location).path)
    text = (local / "MLmodel").read_text()
    mlmodel = yaml.safe_load(text)
    flavor = mlmodel["flavors"]["python_function"]
    assert flavor["model_code_path"] == "mlflow_model_code.py"
    assert {name: a["uri"] for name, a in flavor["artifacts"].items()} == {
        "translator": f"artifacts/{MODEL}", "settings": "artifacts/forcelang.json"}

    def strings(node):
        if isinstance(node, dict):
            for key, value in node.items():
                yield from ((f"{key}.{k}", v) for k, v in strings(value))
        elif isinstance(node, list):
            for value in node:
                yield from strings(value)
        elif isinstance(node, str):
            yield "", node

    absolute = {key.rstrip("."): value for key, value in strings(mlmodel) if value.startswith(("/", "file:"))}
    assert absolute == {"artifact_path": model.artifact_location}
    assert str(Path.cwd()) not in text and str(mlflow_model.CODE_FILE.parent) not in text
    assert not os.path.isabs(model.tags["mlflow.source.name"])

    pins = (local / "requirements.txt").read_text().split()
    assert pins and all("==" in pin and "+" not in pin for pin in pins), pins
    assert any(pin.startswith("mlflow==") for pin in pins)
    for env_file in ("python_env.yaml", "conda.yaml"):
        assert "+" not in (local / env_file).read_text()
    assert all("+" not in pin for pin in mlflow_model.requirements())


def dead_pid() -> int:
    """The pid of a process that has exited and been reaped: an owner that is gone, as after ``kill -9``."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_the_next_stage_marks_failed_the_logged_models_a_dead_stage_left_pending(project):
    """A stage killed (or out of disk) while it logged its model leaves the run RUNNING and the logged model
    PENDING; the next stage's sweep ends the run KILLED and the model FAILED, also one whose run had ended already.
    A model that a live process is logging stays PENDING, and ``@paper`` loads as before."""
    from mlflow.entities import LoggedModelStatus

    from forcelang.tracking import HOST_TAG, PID_TAG

    client = registry()
    train(project)
    experiment_id = client.get_experiment_by_name("forcelang").experiment_id
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        def owned_run(pid: int):
            return client.create_run(experiment_id, run_name=f"train@{MODEL}",
                                     tags={"forcelang.kind": "stage", HOST_TAG: socket.gethostname(),
                                           PID_TAG: str(pid)})

        killed, ended, logging = owned_run(dead_pid()), owned_run(dead_pid()), owned_run(live.pid)
        client.set_terminated(ended.info.run_id, "FAILED")
        pending = {name: client.create_logged_model(experiment_id, name=MODEL, source_run_id=run.info.run_id)
                   for name, run in (("killed", killed), ("ended", ended), ("logging", logging))}
        assert {m.status for m in pending.values()} == {LoggedModelStatus.PENDING}

        again = train(project)  # the next stage (dvc repro -f train@SVM_KNN): its tracking sweeps first
        assert again["version"] == 1 and again["alias"] == "paper"
        status = {name: client.get_logged_model(m.model_id).status for name, m in pending.items()}
        assert status == {"killed": LoggedModelStatus.FAILED, "ended": LoggedModelStatus.FAILED,
                          "logging": LoggedModelStatus.PENDING}
        assert client.get_run(killed.info.run_id).info.status == "KILLED"
        assert client.get_run(ended.info.run_id).info.status == "FAILED"
        assert client.get_run(logging.info.run_id).info.status == "RUNNING"
    finally:
        live.kill()
        live.wait()
    language = mlflow_model.load_language(f"models:/{NAME}@paper", tracking_uri=os.environ["MLFLOW_TRACKING_URI"])
    assert language.params["translate"] == project["translate"]


@pytest.fixture
def own_store(project, monkeypatch) -> Path:
    """The committed project (module docstring) with its store inside it, ``mlflow.db`` and ``mlartifacts/`` as a
    ``dvc repro`` keeps them, ``forcelang-SVM_KNN@paper`` registered there; returns the project folder."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    Path("dvc.yaml").write_text("stages: {}\n")  # a project's root: its store is <root>/mlflow.db
    assert train(project)["alias"] == "paper"
    os.environ.pop("MLFLOW_TRACKING_URI", None)  # set by mlflow.set_tracking_uri in this process's own agent
    assert (Path.cwd() / "mlflow.db").is_file() and (Path.cwd() / "mlartifacts").is_dir()
    return Path.cwd()


def local_locations(folder: Path) -> list[Path]:
    """The local artifact locations the store ``folder/mlflow.db`` records, as paths."""
    from forcelang.tracking_store import _local_path, locations

    return [path for loc in locations(folder / "mlflow.db") if (path := _local_path(loc)) is not None]


def logs_into(folder: Path, params: dict) -> None:
    """A train stage (its model) and a stage with a file artifact run in ``folder``: what they log is inside it."""
    from mlflow import MlflowClient

    os.chdir(folder)
    logged = train(params)
    Path("note.txt").write_text("logged here")
    with stage_run("report", params, keys=["data"]) as run:
        run.log_artifact("note.txt")
        run_id = run.run_id
    os.environ.pop("MLFLOW_TRACKING_URI", None)
    uri = f"sqlite:///{folder / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri, registry_uri=uri)
    model = Path(urllib.parse.urlparse(client.get_logged_model(logged["model_uri"].removeprefix("models:/"))
                                       .artifact_location).path)
    artifacts = Path(urllib.parse.urlparse(client.get_run(run_id).info.artifact_uri).path)
    assert model.is_relative_to(folder / "mlartifacts") and (model / "MLmodel").is_file()
    assert artifacts.is_relative_to(folder / "mlartifacts") and (artifacts / "note.txt").is_file()
    assert all(path.is_relative_to(folder) for path in local_locations(folder)), local_locations(folder)


def test_a_moved_project_loads_its_models_and_logs_into_its_new_folder(own_store, project, tmp_path, monkeypatch,
                                                                       capsys):
    """Moved once, the first load re-roots the store; moved again, ``forcelang reroot-store`` does; a stage then
    logs into the folder where the project is now."""
    from typer.testing import CliRunner

    from forcelang.cli import app

    moved = tmp_path / "moved" / "project"
    moved.parent.mkdir()
    own_store.rename(moved)
    monkeypatch.chdir(moved)
    language = mlflow_model.load_language(f"models:/{NAME}@paper", tracking_uri=f"sqlite:///{moved / 'mlflow.db'}")
    assert language.params["translate"] == project["translate"]
    assert f"was recorded in {own_store} (the project was moved or copied)" in capsys.readouterr().err
    assert local_locations(moved) and all(path.is_relative_to(moved) for path in local_locations(moved))

    again = tmp_path / "again"
    moved.rename(again)
    monkeypatch.chdir(again)
    result = CliRunner().invoke(app, ["reroot-store"])
    assert result.exit_code == 0 and f"was recorded in {moved} " in result.output, result.output
    assert "points into its own folder already" in CliRunner().invoke(app, ["reroot-store"]).output
    assert mlflow_model.load_language(f"models:/{NAME}@paper", tracking_uri=f"sqlite:///{again / 'mlflow.db'}")
    logs_into(again, project)


def test_a_copied_project_reads_and_writes_its_own_folder_never_the_original(own_store, project, tmp_path,
                                                                              monkeypatch, capsys):
    """The store reached through a symbolic link stays as it is (the same folder); a copy re-roots at its first
    stage, which logs into the copy, and loads its models from there; the original is not touched: the same files
    with the same sizes and times, its store still pointing into itself."""
    from forcelang.tracking_store import follow_move

    link = tmp_path / "link"
    link.symlink_to(own_store)
    recorded = local_locations(own_store)
    assert follow_move(link / "mlflow.db") is None and local_locations(own_store) == recorded

    def listing(folder: Path) -> dict[str, tuple[int, int]]:
        return {p.relative_to(folder).as_posix(): (p.lstat().st_size, p.lstat().st_mtime_ns)
                for p in [folder, *folder.rglob("*")]}

    copy = tmp_path / "copy"
    shutil.copytree(own_store, copy, symlinks=True)
    before = listing(own_store)
    logs_into(copy, project)
    assert f"was recorded in {own_store} (the project was moved or copied)" in capsys.readouterr().err
    language = mlflow_model.load_language(f"models:/{NAME}@paper", tracking_uri=f"sqlite:///{copy / 'mlflow.db'}")
    assert language.params["translate"] == project["translate"]
    assert listing(own_store) == before
    assert local_locations(own_store) == recorded and all(p.is_relative_to(own_store) for p in recorded)


@pytest.fixture
def stage_project(project) -> dict:
    """The committed project (module docstring) holding what ``python -m stages.train MODEL`` reads (profiles, index,
    phrase table, reference scales of a small synthetic study), every neural model at 1 epoch; returns its params."""
    import numpy as np
    import pandas as pd

    from conftest import synthetic_study
    from forcelang import io, vocab
    from forcelang.phrases import PhraseTable

    params = copy.deepcopy(project)
    for section in params.values():
        if isinstance(section, dict) and "epochs" in section:
            section["epochs"] = 1
    paths = params["paths"]
    impulse, phrases = synthetic_study(repeats=1)
    io.save_npz(paths["profiles"], impulse=impulse, t=np.linspace(0, 4, 256),
                force=np.zeros((len(impulse), 3, 256), np.float32))
    io.write_parquet(paths["index"], pd.DataFrame({
        "row": np.arange(len(phrases)), "participant": "p00", "procedure": "phrase_to_force",
        "trial": np.arange(len(phrases)), "phrase": [vocab.phrase_text(*p) for p in phrases],
        "modifier": [m for m, _ in phrases], "direction": [d for _, d in phrases], "scale": 1.0}))
    vectors = np.random.default_rng(0).normal(size=(len(vocab.MVV_PHRASES), 16))
    PhraseTable(phrases=vocab.MVV_PHRASES, vectors=vectors, model="random-16").save_npz(paths["phrase_embeddings"])
    io.write_text(paths["norm_stats"], "participant,scale\np00,2.0\np01,3.0\n")
    Path("params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return params


def test_training_a_model_twice_registers_one_version_for_every_declared_model(stage_project, capsys):
    """The train stage twice for every declared model, as ``dvc repro -f train_b@MODEL`` reruns it: first in this
    process, then in a fresh one (other object ids, another clock, another hash seed), the stage's ``main`` for each
    model in turn, as ``python -m stages.train MODEL`` calls it (one process for all: each costs ~10 s of imports).
    One version per model, and model folders of the same bytes, so the round trip downstream of them is unchanged
    for DVC too."""
    import sys

    from conftest import REPO, tree_digest
    from forcelang.models import declared
    from stages import train as train_stage

    models, folder = list(declared(stage_project)), Path(stage_project["paths"]["models"])
    for model in models:
        train_stage.main(model)
        assert f"(forcelang-{model} version 1)" in capsys.readouterr().out
    first = tree_digest(folder)
    script = f"from stages.train import main\nfor model in {models!r}:\n    main(model)\n"
    done = subprocess.run([sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": str(REPO)},
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    for model in models:
        assert f"(forcelang-{model} version 1)" in done.stdout, done.stdout
    assert tree_digest(folder) == first
    client = registry()
    for model in models:
        found = client.search_model_versions(f"name = '{mlflow_model.registered_name(model)}'")
        assert [str(v.version) for v in found] == ["1"], model

"""The translators as logged MLflow models (``forcelang/mlflow_model.py``, ``StageRun.log_translator``): a logged
model names no path of the machine and pins versions PyPI holds.

The project: a git repository holding the repository's params.yaml (packaged encoder, tracking on into a temp SQLite
store) and two small participants in ``data/raw``, all committed; cwd there, no DVC environment. Its translator is
an SVM_KNN fitted once on a small synthetic study. Tests of the whole pipeline: tests/test_mlflow_model.py.
"""

from __future__ import annotations

import os
import subprocess
import urllib.parse
from pathlib import Path

import pytest
import yaml

from forcelang import mlflow_model
from forcelang.tracking import stage_run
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

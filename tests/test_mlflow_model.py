"""The translators as MLflow models (``forcelang/mlflow_model.py``): what ``predict`` answers, and end to end what the
train stages log and register, a fresh process loading ``models:/forcelang-<MODEL>@paper``, ``forcelang translate
--model models:/...``, and ``mlflow models serve`` answering over HTTP. The registry's rules on their own (``@paper``,
experiments, version reuse, the MLmodel's paths): tests/test_mlflow_registry.py.

The end-to-end project: 3 simulated participants, the packaged MiniLM encoder, tracking on into the project's own
SQLite store, and ``dvc repro train_s@DAE_S train_b@SVM_KNN`` at 3 epochs (its stages up to the two trainings).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import yaml

from forcelang import io, mlflow_model
from forcelang.models import make_model, phrase_vectors
from forcelang.translate import ForceLanguage
from forcelang.vocab import phrase_label
from conftest import copy_project, repo_params, synthetic_study, with_packaged_encoder

VENV_BIN = Path(sys.executable).parent
TEXT = "move gently forward"


def ramp_recording(direction: np.ndarray, *, samples: int = 200, duration: float = 3.0) -> pd.DataFrame:
    """A push along ``direction`` (3,) N that rises over the first second and holds."""
    t = np.linspace(0.0, duration, samples)
    force = np.clip(t, 0.0, 1.0)[:, None] * direction[None, :]
    return pd.DataFrame({"t": t, "fx": force[:, 0], "fy": force[:, 1], "fz": force[:, 2]})


# ------------------------------------------------------------------------------------------------ predict


@pytest.fixture(scope="module")
def language() -> ForceLanguage:
    params = repo_params()
    impulse, phrases = synthetic_study(repeats=3)
    vectors = phrase_vectors(params, "SVM_KNN", phrases, "unused")
    model = make_model(params, "SVM_KNN", phrase_vectors=vectors).fit(impulse, phrases)
    return ForceLanguage(translator=model, params=params, reference_scale=2.0)


def test_text_rows_get_the_phrase_similarity_and_force_curve(language):
    out = mlflow_model.predict(language, pd.DataFrame({"text": [TEXT, "I like apples."]}))
    expected = language.translate_many([TEXT, "I like apples."])
    assert list(out["text"]) == [TEXT, "I like apples."]
    assert list(out["phrase"]) == [r.phrase_text for r in expected]
    assert list(zip(out["modifier"], out["direction"])) == [r.phrase for r in expected]
    assert out["confidence"].tolist() == pytest.approx([r.confidence for r in expected])
    assert list(out["method"]) == ["compose", "compose"]
    force = np.asarray(out["force"][0])
    assert force.shape == (256, 3) and np.array_equal(force, expected[0].force)
    assert np.asarray(out["t"][0]).shape == (256,) and out["t"][0][-1] == 4.0
    assert not np.asarray(out["force"][1]).any()  # the empty phrase: no force


def test_recordings_are_described_one_row_each_in_order_of_appearance(language):
    forward, left = ramp_recording(np.array([0.0, 3.0, 0.0])), ramp_recording(np.array([-3.0, 0.0, 0.0]))
    frame = pd.concat([forward.assign(recording="push-2"), left.assign(recording="push-1")], ignore_index=True)
    out = mlflow_model.predict(language, frame)
    assert list(out["recording"]) == ["push-2", "push-1"]
    expected = [language.describe(r["t"], r[["fx", "fy", "fz"]]) for r in (forward, left)]
    assert list(zip(out["modifier"], out["direction"])) == expected
    one = mlflow_model.predict(language, forward)  # no recording column: the whole frame is one recording
    assert list(one["recording"]) == ["0"] and (one["modifier"][0], one["direction"][0]) == expected[0]


@pytest.mark.parametrize("frame, message", [
    (pd.DataFrame({"text": ["x"], "t": [0.0], "fx": [0.0], "fy": [0.0], "fz": [0.0]}), "got both"),
    (pd.DataFrame({"speech": ["x"]}), "expected a 'text' column .* or the columns t, fx, fy, fz"),
    (pd.DataFrame({"t": [0.0, 1.0], "fx": [0.0, 1.0]}), "the columns t, fx, fy, fz"),
    (pd.DataFrame({"t": [0.0, 0.5, 1.0], "fx": [1.0, None, 1.0], "fy": [0.0] * 3, "fz": [0.0] * 3}),
     r"recording '0': row\(s\) \[1\] hold a missing or non-numeric sample"),
    (pd.DataFrame({"t": [0.0, 1.0], "fx": [0.0, 0.0], "fy": [0.0, 0.0], "fz": [0.0, 0.0]}), "recording '0': no force"),
    (pd.DataFrame({"text": ["move left", "left and right", "push it"]}),
     r"^text 1 'left and right': refused \(confidence 1.000\): contradicts itself: .*; text 2 'push it': refused "
     r"\(confidence 1.000\): names a movement \('push'\) but no direction"),
])
def test_a_request_it_cannot_answer_is_an_invalid_parameter(language, frame, message):
    from mlflow.exceptions import MlflowException

    with pytest.raises(MlflowException, match=message) as err:
        mlflow_model.predict(language, frame)
    assert err.value.error_code == "INVALID_PARAMETER_VALUE"  # mlflow models serve: HTTP 400


def test_the_served_model_maps_text_with_the_recorded_method(language, tmp_path):
    from forcelang.models import save_model

    save_model(language.translator, tmp_path / "SVM_KNN")
    for method in ("compose", "nearest_phrase", None):  # None: settings of a model logged without the key
        params = mlflow_model.served_params(language.params)
        params["translate"] = {k: v for k, v in params["translate"].items() if k != "method"}
        if method:
            params["translate"]["method"] = method
        io.write_json(tmp_path / "forcelang.json", {"params": params, "reference_scale": 2.0})
        model = mlflow_model.TranslatorModel()
        model.load_context(SimpleNamespace(artifacts={"settings": str(tmp_path / "forcelang.json"),
                                                      "translator": str(tmp_path / "SVM_KNN")}))
        out = model.predict(None, pd.DataFrame({"text": ["push it sharply to the left"]}))
        assert list(out["method"]) == [method or "nearest_phrase"]
        if method == "compose":
            assert (out["modifier"][0], out["direction"][0]) == ("sharply", "left")


def test_the_model_digest_follows_the_files_and_the_settings(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "weights.safetensors").write_bytes(b"abc")
    first = mlflow_model.folder_digest(tmp_path, {"reference_scale": 1.0})
    assert mlflow_model.folder_digest(tmp_path, {"reference_scale": 1.0}) == first
    assert mlflow_model.folder_digest(tmp_path, {"reference_scale": 2.0}) != first
    (tmp_path / "weights.safetensors").write_bytes(b"abd")
    assert mlflow_model.folder_digest(tmp_path, {"reference_scale": 1.0}) != first


def test_logging_and_loading_a_translator_draws_no_download_bars(language, tmp_path, capfd):
    """MLflow's "Downloading artifacts" bars stay out of a train stage's log (log_model loads the model back) and of
    ``forcelang describe --model runs:/...`` (which downloads it), with no MLflow setting in the environment."""
    import mlflow
    from forcelang.models import save_model

    save_model(language.translator, tmp_path / "SVM_KNN")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with mlflow_model._store(uri):  # the process's MLflow URIs are put back afterwards
        experiment = mlflow.create_experiment("bars", (tmp_path / "mlartifacts").as_uri())
        with mlflow.start_run(experiment_id=experiment) as run:
            mlflow_model.log_translator(mlflow, run_id=run.info.run_id, model="SVM_KNN", folder=tmp_path / "SVM_KNN",
                                        params=language.params, reference_scale=2.0, register=False)
    assert "Downloading artifacts" not in capfd.readouterr().err

    push = ramp_recording(np.array([0.0, 3.0, 0.0]))
    push.to_csv(tmp_path / "push.csv", index=False)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")} | {"MLFLOW_TRACKING_URI": uri}
    done = subprocess.run([str(VENV_BIN / "forcelang"), "describe", "push.csv", "--model",
                           f"runs:/{run.info.run_id}/SVM_KNN"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    modifier, direction = language.describe(push["t"], push[["fx", "fy", "fz"]])
    assert done.stdout.startswith(f"push.csv: {phrase_label(modifier, direction)}"), done.stdout
    assert "Downloading artifacts" not in done.stderr, done.stderr[-3000:]


# ------------------------------------------------------------------------------------------------ end to end


def sh(*args: str, cwd: Path, env: dict[str, str] | None = None) -> str:
    done = subprocess.run([str(VENV_BIN / args[0]), *args[1:]], cwd=cwd, capture_output=True, text=True,
                          env={"PATH": f"{VENV_BIN}:/usr/bin:/bin", "HOME": str(cwd), "FORCELANG_QUIET": "1",
                               **(env or {})})
    assert done.returncode == 0, f"{' '.join(args)} failed:\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    return done.stdout


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    from forcelang.simulate import simulate_study

    root = copy_project(tmp_path_factory.mktemp("registry"))
    simulate_study(root / "data" / "raw", participants=3, seed=0)
    params = with_packaged_encoder(yaml.safe_load((root / "params.yaml").read_text()))
    params["DAE_S"].update(epochs=3, hidden=[64, 32])
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "add", "-A"], cwd=root, check=True, capture_output=True)
    subprocess.run([*git, "commit", "-qm", "project"], cwd=root, check=True, capture_output=True)
    sh("dvc", "repro", "train_s@DAE_S", "train_b@SVM_KNN", cwd=root)
    return root


def client(project: Path):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{project / 'mlflow.db'}"
    return MlflowClient(tracking_uri=uri, registry_uri=uri)


def stage_runs(project: Path, stage: str) -> list:
    store = client(project)
    experiment = store.get_experiment_by_name("forcelang")
    return store.search_runs([experiment.experiment_id], f"tags.`dvc.stage` = '{stage}'",
                             order_by=["attributes.start_time ASC"])


@pytest.mark.slow
def test_train_stages_log_and_register_their_translators(project):
    store = client(project)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=project, capture_output=True, text=True).stdout.strip()
    for model in ("DAE_S", "SVM_KNN"):
        (version,) = store.search_model_versions(f"name = 'forcelang-{model}'")
        run = stage_runs(project, f"train_{'s' if model == 'DAE_S' else 'b'}@{model}")[0]
        pipeline = store.get_run(run.data.tags["mlflow.parentRunId"])
        assert str(version.version) == "1" and version.run_id == run.info.run_id
        assert version.tags["data.fingerprint"] == pipeline.data.tags["data.fingerprint"]
        assert version.tags["data.participants"] == pipeline.data.tags["data.participants"] == "p00,p01,p02"
        assert version.tags["git.commit"] == commit
        assert json.loads(version.tags["params"])[model] == yaml.safe_load((project / "params.yaml").read_text())[model]
        assert run.data.tags["forcelang.model_version"] == "1" and run.data.tags["forcelang.model_alias"] == "paper"
        paper = store.get_model_version_by_alias(f"forcelang-{model}", "paper")  # `dvc repro` of the commit
        assert str(paper.version) == "1" and "dvc.exp_name" not in version.tags
        assert version.tags["forcelang.config_key"].startswith(f"{model}-")
        assert version.description == (f"{model}, pipeline run on data/raw with the committed params "
                                       "(the faithful default)")
        logged = store.get_logged_model(run.data.tags["forcelang.model_uri"].removeprefix("models:/"))
        assert logged.source_run_id == run.info.run_id and logged.name == model
        local = Path(urllib.parse.urlparse(logged.artifact_location).path)
        files = {p.relative_to(local).as_posix() for p in local.rglob("*") if p.is_file()}
        weights = "weights.safetensors" if model == "DAE_S" else "model.skops"
        assert {"MLmodel", "mlflow_model_code.py", "artifacts/forcelang.json", f"artifacts/{model}/config.json",
                f"artifacts/{model}/{weights}"} <= files
        assert not [f for f in files if f.endswith((".pkl", ".pickle", ".pyc"))], files  # a model from code
        settings = json.loads((local / "artifacts" / "forcelang.json").read_text())
        assert settings["params"]["translate"]["method"] == "compose"  # a served model maps text as this project


@pytest.mark.slow
def test_a_fresh_process_loads_the_registered_model_and_translates_both_ways(project, tmp_path):
    raw = pd.read_csv(project / "data" / "raw" / "p00" / "forces.csv")
    trial = raw[(raw.procedure == raw.procedure.iloc[0]) & (raw.trial == raw.trial.iloc[0])]
    trial[["t", "fx", "fy", "fz"]].to_csv(tmp_path / "push.csv", index=False)
    script = f"""
import json, mlflow, pandas as pd
model = mlflow.pyfunc.load_model("models:/forcelang-DAE_S@paper")
text = model.predict(pd.DataFrame({{"text": [{TEXT!r}]}}))
push = model.predict(pd.read_csv({str(tmp_path / "push.csv")!r}))
print(json.dumps({{"phrase": text.phrase[0], "force": text.force[0], "described": push.phrase[0]}}))
"""
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{project / 'mlflow.db'}"}
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    answer = json.loads(done.stdout.strip().splitlines()[-1])
    local = ForceLanguage.load(project / "models", "DAE_S")
    expected = local.translate(TEXT)
    assert answer["phrase"] == expected.phrase_text
    np.testing.assert_allclose(np.asarray(answer["force"]), expected.force, rtol=0, atol=1e-9)
    assert answer["described"] == phrase_label(*local.describe_csv(tmp_path / "push.csv")[0].phrase)


def translate_cli(project: Path, monkeypatch, *args: str):
    """``forcelang translate ...`` in this process, run from the project root against its store."""
    from typer.testing import CliRunner

    from forcelang.cli import app

    monkeypatch.chdir(project)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)  # the project's own store, as a user's shell has it
    return CliRunner().invoke(app, ["translate", *args])


@pytest.mark.slow
def test_translate_takes_a_model_uri_as_well_as_a_folder(project, tmp_path, monkeypatch):
    result = translate_cli(project, monkeypatch, TEXT, "--model", "models:/forcelang-DAE_S@paper",
                           "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    expected = ForceLanguage.load(project / "models", "DAE_S").translate(TEXT)
    assert f"-> {expected.phrase_text}" in result.output
    written = pd.read_csv(tmp_path / "move-gently-forward.csv")
    np.testing.assert_allclose(written[["fx", "fy", "fz"]].to_numpy(), expected.force, atol=1e-6)

    result = translate_cli(project, monkeypatch, TEXT, "--model", "models:/forcelang-NOPE@paper")
    assert result.exit_code == 1 and "forcelang-NOPE" in result.output and "Traceback" not in result.output
    import mlflow  # loading from the project's store (the CLI's URI ends in ?timeout=) left the process's URIs alone

    assert "MLFLOW_REGISTRY_URI" not in os.environ and "MLFLOW_TRACKING_URI" not in os.environ
    assert "timeout=" not in mlflow.get_registry_uri() and "timeout=" not in mlflow.get_tracking_uri()


@pytest.mark.slow
def test_an_unchanged_retrain_adds_no_version_and_a_changed_one_does(project, monkeypatch, tmp_path):
    store = client(project)
    for model, stage in (("DAE_S", "train_s@DAE_S"), ("SVM_KNN", "train_b@SVM_KNN")):
        outs = yaml.safe_load((project / "dvc.lock").read_text())["stages"][stage]["outs"]
        sh("dvc", "repro", "-f", stage, cwd=project)  # same inputs, same fit (seeded): same files, same model
        assert [str(v.version) for v in store.search_model_versions(f"name = 'forcelang-{model}'")] == ["1"]
        assert stage_runs(project, stage)[-1].data.tags["forcelang.model_version"] == "1"
        assert yaml.safe_load((project / "dvc.lock").read_text())["stages"][stage]["outs"] == outs  # roundtrip: as is
    params = yaml.safe_load((project / "params.yaml").read_text())
    params["DAE_S"]["lr"] = 0.002
    (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    sh("dvc", "repro", "train_s@DAE_S", cwd=project)  # an uncommitted edit: a new version, @paper stays
    versions = {str(v.version): v for v in store.search_model_versions("name = 'forcelang-DAE_S'")}
    assert sorted(versions) == ["1", "2"]
    assert json.loads(versions["2"].tags["params"])["DAE_S"]["lr"] == 0.002
    assert str(store.get_model_version_by_alias("forcelang-DAE_S", "paper").version) == "1"
    assert versions["2"].description.endswith("params differ from params.yaml at git HEAD in DAE_S")
    result = translate_cli(project, monkeypatch, TEXT, "--model", "models:/forcelang-DAE_S@paper",
                           "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    first = pd.read_csv(tmp_path / "move-gently-forward.csv")
    result = translate_cli(project, monkeypatch, TEXT, "--model", "models:/forcelang-DAE_S/latest",
                           "--out", str(tmp_path / "latest"))
    assert not first.equals(pd.read_csv(tmp_path / "latest" / "move-gently-forward.csv"))  # version 1 is not 2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def post(port: int, body: dict) -> tuple[int, dict]:
    request = urllib.request.Request(f"http://127.0.0.1:{port}/invocations", data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=120) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


@pytest.mark.slow
def test_mlflow_models_serve_answers_phrase_to_force_and_force_to_phrase(project):
    port = free_port()
    # as the docs' line is pasted: the project's store found from the working directory, the venv not on PATH
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"} | {"PATH": "/usr/bin:/bin"}
    server = subprocess.Popen([str(VENV_BIN / "forcelang"), "serve", "DAE_S", "--port", str(port)],
                              cwd=project, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 180
        while True:
            assert server.poll() is None, f"forcelang serve exited: {server.stdout.read()[-3000:]}"
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2)
                break
            except OSError:
                assert time.monotonic() < deadline, "forcelang serve did not answer /ping within 180 s"
                time.sleep(0.5)
        # the version @paper names (models/DAE_S holds the last retrain's model when the tests before ran)
        local = mlflow_model.load_language("models:/forcelang-DAE_S@paper",
                                           tracking_uri=f"sqlite:///{project / 'mlflow.db'}")

        status, answer = post(port, {"dataframe_split": {"columns": ["text"], "data": [[TEXT]]}})
        assert status == 200, answer
        (row,) = answer["predictions"]
        expected = local.translate(TEXT)
        assert row["phrase"] == expected.phrase_text and row["confidence"] == pytest.approx(expected.confidence)
        np.testing.assert_allclose(np.asarray(row["force"]), expected.force, rtol=0, atol=1e-9)

        push = ramp_recording(np.array([0.0, 3.0, 0.0]))
        status, answer = post(port, {"dataframe_records": push.assign(recording=7).to_dict(orient="records")})
        assert status == 200, answer
        modifier, direction = local.describe(push["t"], push[["fx", "fy", "fz"]])
        assert answer["predictions"] == [{"recording": "7", "phrase": phrase_label(modifier, direction),
                                          "modifier": modifier, "direction": direction}]

        status, answer = post(port, {"dataframe_records": [{"speech": "x"}]})
        assert status == 400 and "expected a 'text' column" in answer["message"]
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()


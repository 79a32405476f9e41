"""End to end: ``dvc repro`` of the real pipeline on a tiny simulated study, then a DAE_S param change that reruns
exactly the DAE_S evaluations, train_s@DAE_S and what follows.

The study is run with params a user changes: profiles of 128 steps over 3.5 s (not the paper's 256 over 4 s), and
a sixth model, ``DAE_B_SMALL``, added as ``docs/architecture.md`` says (one line under ``models``, one params
section), so every stage derives its dimensions and its model list from the params; and AXIS_X, declared as
params/beyond.yaml declares it.
"""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
import time
from io import StringIO
from pathlib import Path

import pandas as pd
import pytest
import yaml

from forcelang.metrics import METRICS
from conftest import copy_project, with_packaged_encoder

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
MODELS = ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_B_SMALL", "DAE_S", "AXIS_X"]  # the report's order
NEURAL = ["DMLP_B", "DMLP_S", "DAE_B", "DAE_B_SMALL", "DAE_S"]
STEPS, DURATION = 128, 3.5
SETTINGS = ["in_distribution", "ood_modifier", "ood_direction", "loso"]

pytestmark = pytest.mark.slow


def sh(*args: str, cwd: Path, env: dict[str, str] | None = None) -> str:
    done = subprocess.run([str(VENV_BIN / args[0]), *args[1:]], cwd=cwd, capture_output=True, text=True,
                          env={"PATH": f"{VENV_BIN}:/usr/bin:/bin", "HOME": str(cwd), "FORCELANG_QUIET": "1",
                               **(env or {})})
    assert done.returncode == 0, f"{' '.join(args)} failed:\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    return done.stdout


def stages_run(output: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", output))


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    from forcelang.simulate import simulate_study

    root = copy_project(tmp_path_factory.mktemp("pipeline"))
    simulate_study(root / "data" / "raw", participants=3, seed=0)
    trials = pd.concat(pd.read_csv(p / "trials.csv", keep_default_na=False) for p in (root / "data" / "raw").iterdir())
    trials = trials[trials.procedure == "phrase_to_force"]

    params = with_packaged_encoder(yaml.safe_load((root / "params.yaml").read_text()))
    params["models"]["binary"]["DAE_B_SMALL"] = "dae"
    params["DAE_B_SMALL"] = {**params["DAE_B"], "hidden": [32], "latent_dim": 4}
    params["models"]["sbert"]["AXIS_X"] = "axis"
    params["preprocess"].update(steps=STEPS, duration=DURATION)
    for model in NEURAL:
        params[model]["epochs"] = 3
    params["eval"].update(settings=SETTINGS, workers=1)
    params["eval"]["in_distribution"]["seeds"] = 2
    params["eval"]["ood_modifier"]["words"] = sorted(set(trials.modifier) - {""})[:2]
    params["eval"]["ood_direction"]["words"] = sorted(set(trials.direction) - {""})[:2]
    params["tracking"]["enabled"] = False
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (root / "repro.log").write_text(sh("dvc", "repro", cwd=root))
    return root


def test_every_stage_script_exists():
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    scripts = {re.search(r"-m stages\.(\w+)", stage["cmd"]).group(1) for stage in stages.values()}
    assert scripts and all((REPO / "stages" / f"{s}.py").is_file() for s in scripts)


def test_repro_writes_every_output(project):
    from forcelang import io

    profiles = io.load_npz(project / "data" / "processed" / "profiles.npz")
    assert profiles["impulse"].shape[1] == 3 * STEPS and profiles["t"][-1] == pytest.approx(DURATION)
    predictions = io.load_npz(project / "reports" / "eval" / "loso" / "DAE_B_SMALL" / "predictions.npz")
    assert predictions["impulse"].shape[1] == 3 * STEPS
    reports = project / "reports"
    summary = json.loads((reports / "metrics.json").read_text())
    assert list(summary) == SETTINGS
    assert all(list(summary[s]) == MODELS and list(summary[s]["DAE_S"]) == list(METRICS) for s in SETTINGS)
    results = pd.read_parquet(reports / "results.parquet")
    assert results.groupby("setting")["split"].nunique().to_dict() == {
        "in_distribution": 2, "ood_modifier": 2, "ood_direction": 2, "loso": 3}
    for s in SETTINGS:
        assert (reports / "figures" / f"{s}.png").exists()
        assert (reports / "figures" / f"examples_{s}.png").exists()
        for model in MODELS:
            assert (reports / "eval" / s / model / "trials.parquet").exists()
    assert (reports / "figures" / "ood_direction_FDAcc.png").exists()
    assert (reports / "figures" / "loso_PhraseSim.png").exists()
    assert (reports / "README.md").exists() and (reports / "examples.csv").exists()
    readme = (reports / "README.md").read_text()
    # the report names the encoder (MiniLM in tests) and what departs from the authors' code (the tiny epochs)
    assert "all-MiniLM-L6-v2" in readme and "`DAE_S.epochs: 3` (code: 1024)" in readme
    cycles = pd.read_csv(reports / "roundtrip.csv")
    assert len(cycles) == len(MODELS) ** 2 and cycles["phrases"].eq(235).all() and "## Round trip" in readme
    for model in MODELS:
        assert (project / "models" / model / "config.json").exists()
    shown = json.loads(sh("dvc", "metrics", "show", "--json", cwd=project))
    assert "reports/metrics.json" in json.dumps(shown)
    sh("dvc", "plots", "show", "-o", "plots_html", cwd=project)
    assert (project / "plots_html" / "index.html").exists()


def test_one_settings_params_rerun_only_that_setting(project):
    """Splits are one file per setting: a third in-distribution seed reruns that setting's splits, its seven
    evaluations and the report, and leaves the OOD and loso stages and the trained models alone."""
    params = yaml.safe_load((project / "params.yaml").read_text())
    params["eval"]["in_distribution"]["seeds"] = 3
    (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    evaluations = {f"evaluate_b@in_distribution-{m}" for m in ("SVM_KNN", "DMLP_B", "DAE_B", "DAE_B_SMALL")} | {
        f"evaluate_s@in_distribution-{m}" for m in ("DMLP_S", "DAE_S", "AXIS_X")}
    assert stages_run(sh("dvc", "repro", cwd=project)) == {"splits@in_distribution", "report"} | evaluations
    results = pd.read_parquet(project / "reports" / "results.parquet")
    assert results[results.setting == "in_distribution"]["split"].nunique() == 3
    assert json.loads(sh("dvc", "status", "--json", cwd=project)) == {}


def test_dae_s_change_reruns_only_dae_s_and_logs_them_to_mlflow(project):
    """Tracking is switched on for this second repro only (``tracking.*`` is no stage's param), into a temporary
    SQLite store: the pipeline run holds one run per executed stage, evaluation stages a nested run per
    (setting, model) with per-split steps and summaries named as in docs/method.md §8, train and report their artifacts."""
    params = yaml.safe_load((project / "params.yaml").read_text())
    params["DAE_S"]["lr"] = 0.002
    params["tracking"]["enabled"] = True
    (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    changed = set(json.loads(sh("dvc", "status", "--json", cwd=project)))
    dae_s = {f"evaluate_s@{s}-DAE_S" for s in SETTINGS} | {"train_s@DAE_S"}
    # the report reads DAE_S.* too: its configuration section names every param that departs from the authors' code
    assert changed == dae_s | {"report"}
    uri = f"sqlite:///{project / 'mlflow.db'}"
    downstream = {"roundtrip", "report"}  # the retrained DAE_S goes through the round trip again
    assert stages_run(sh("dvc", "repro", cwd=project, env={"MLFLOW_TRACKING_URI": uri})) == dae_s | downstream

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri, registry_uri=uri)  # registry: else the process's, not this store's
    experiment = client.get_experiment_by_name("forcelang")
    runs = client.search_runs([experiment.experiment_id], max_results=100)
    kinds = {r.info.run_id: r.data.tags.get("forcelang.kind") for r in runs}
    pipelines = [r for r in runs if kinds[r.info.run_id] == "pipeline"]
    assert len(pipelines) == 1
    pipeline = pipelines[0]
    stage_runs = {r.info.run_name: r for r in runs if kinds[r.info.run_id] == "stage"}
    assert set(stage_runs) == dae_s | downstream
    assert all(r.data.tags["mlflow.parentRunId"] == pipeline.info.run_id for r in stage_runs.values())
    assert stage_runs["train_s@DAE_S"].data.params["DAE_S.lr"] == "0.002"
    assert pipeline.data.metrics["in_distribution.DAE_S.PhraseSim"] == pytest.approx(
        json.loads((project / "reports" / "metrics.json").read_text())["in_distribution"]["DAE_S"]["PhraseSim"]["mean"])

    nested = {r.info.run_name: r for r in runs if kinds[r.info.run_id] == "nested"}
    child = nested["in_distribution/DAE_S"]
    assert child.data.tags["mlflow.parentRunId"] == stage_runs["evaluate_s@in_distribution-DAE_S"].info.run_id
    history = client.get_metric_history(child.info.run_id, "PhraseSim")
    assert sorted(m.step for m in history) == [0, 1, 2]  # one step per in-distribution split (3 seeds by now)
    assert "in_distribution.DAE_S.FPAcc" in child.data.metrics

    artifacts = {a.path for a in client.list_artifacts(stage_runs["report"].info.run_id)}
    assert {"figures", "metrics.json"} <= artifacts
    train = stage_runs["train_s@DAE_S"]  # the translator as an MLflow model, registered (tests/test_mlflow_model.py)
    assert train.data.tags["forcelang.model_uri"].startswith("models:/m-")
    assert client.get_model_version("forcelang-DAE_S", train.data.tags["forcelang.model_version"]).run_id == \
        train.info.run_id


def test_a_queued_experiment_after_the_committed_baseline_runs_only_the_stages_it_touches(project):
    """The README's loop: commit the run as the baseline, queue an experiment, run the queue. The experiment runs
    in a copy of the project and restores every stage its change leaves alone from DVC's run-cache (no output is
    `persist` or an uncached plain output); `dvc exp show` and `dvc metrics diff` compare it with the baseline."""
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "add", "-A"], cwd=project, check=True, capture_output=True)
    subprocess.run([*git, "commit", "-qm", "Baseline run"], cwd=project, check=True, capture_output=True)
    assert json.loads(sh("dvc", "status", "--json", cwd=project)) == {}

    sh("dvc", "exp", "run", "--queue", "-n", "lr-0.003", "-S", "DMLP_B.lr=0.003", cwd=project)
    sh("dvc", "queue", "start", cwd=project)
    deadline = time.monotonic() + 900
    while re.search(r"\b(Queued|Running)\b", sh("dvc", "queue", "status", cwd=project)):
        assert time.monotonic() < deadline, "the queued experiment did not finish within 15 min"
        time.sleep(3)
    assert "Success" in sh("dvc", "queue", "status", cwd=project)
    dmlp_b = {f"evaluate_b@{s}-DMLP_B" for s in SETTINGS} | {"train_b@DMLP_B"}
    assert stages_run(sh("dvc", "queue", "logs", "lr-0.003", cwd=project)) == dmlp_b | {"roundtrip", "report"}

    shown = list(csv.DictReader(StringIO(sh("dvc", "exp", "show", "--csv", cwd=project))))
    baseline = next(row for row in shown if row["typ"] == "baseline" and row["rev"] != "workspace")  # the commit
    experiment = next(row for row in shown if row["Experiment"] == "lr-0.003")
    column = "in_distribution.DMLP_B.FPAcc.mean"
    assert float(baseline[column]) == pytest.approx(  # the baseline's value, not `!`
        json.loads((project / "reports" / "metrics.json").read_text())["in_distribution"]["DMLP_B"]["FPAcc"]["mean"])
    assert float(experiment[column]) != float(baseline[column])
    diff = sh("dvc", "metrics", "diff", "HEAD", "lr-0.003", "--json", cwd=project)
    changed = json.loads(diff)["reports/metrics.json"]
    assert column in changed and not any(".DAE_S." in key for key in changed)  # only DMLP_B's metrics moved
    assert (project / "params.yaml").read_text() == subprocess.run(
        ["git", "show", "HEAD:params.yaml"], cwd=project, capture_output=True, text=True, check=True).stdout

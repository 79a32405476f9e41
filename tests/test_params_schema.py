"""``forcelang.params_schema``: params.yaml checked first, by every stage and by ``forcelang check-params``; a bad
param is one line naming its key, and no traceback; what the project ships and the tests write passes."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from conftest import REPO, repo_params
from forcelang import params_schema
from forcelang.cli import app
from forcelang.params_schema import ParamsError, check, load

#: (key, value, the stage that would read it): each was a traceback, a bare conversion error or no error at all
#: (eval.workers: 0 passed wherever every split was checkpointed already).
BAD = [
    ("preprocess.steps", 0, ["resample"]),  # ZeroDivisionError in resample
    ("DAE_B.lr", "abc", ["train", "DAE_B"]),  # could not convert string to float: 'abc'
    ("eval.workers", "many", ["evaluate", "in_distribution", "DAE_B"]),  # invalid literal for int()
    ("DAE_B.epochs", -1, ["evaluate", "in_distribution", "DAE_B"]),  # raised in a worker, under its tracebacks
    ("DAE_B.lamda", 0.01, ["train", "DAE_B"]),  # an unknown key (a typo of lambda, which stays)
    ("eval.workers", 0, ["evaluate", "in_distribution", "DAE_B"]),
]


def with_value(params: dict, key: str, value) -> dict:
    params = copy.deepcopy(params)
    *sections, last = key.split(".")
    section = params
    for name in sections:
        section = section[name]
    section[last] = value
    return params


def write(folder: Path, params: dict) -> Path:
    (folder / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False), encoding="utf-8")
    return folder / "params.yaml"


@pytest.mark.parametrize("key, value, stage", BAD, ids=[f"{k}={v!r}" for k, v, _ in BAD])
def test_a_bad_param_is_one_line_naming_its_key_from_a_stage_and_from_check_params(tmp_path, monkeypatch, key,
                                                                                     value, stage):
    write(tmp_path, with_value(repo_params(), key, value))
    done = subprocess.run([sys.executable, "-m", f"stages.{stage[0]}", *stage[1:]], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    [line] = done.stderr.splitlines()
    assert line.startswith(f"forcelang: params.yaml: {key}: "), line
    assert done.stdout == "" and list(tmp_path.iterdir()) == [tmp_path / "params.yaml"]  # nothing ran

    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["check-params"])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert result.stderr.splitlines() == [line.replace("forcelang: ", "error: ", 1)]
    if key == "DAE_B.lamda":  # the accepted keys as params.yaml spells them
        assert ", lambda, " in line and "lambda_" not in line


@pytest.mark.parametrize("overlays", [[], ["params/quick.yaml"], ["params/improvements.yaml"], ["params/beyond.yaml"]])
def test_the_shipped_params_and_their_overlays_pass(overlays, monkeypatch):
    monkeypatch.chdir(REPO)
    assert load("params.yaml", overlays)["models"]
    result = CliRunner().invoke(app, ["check-params", *[f for o in overlays for f in ("--overlay", o)]])
    assert result.exit_code == 0 and result.stdout == " + ".join(["params.yaml", *overlays]) + ": OK\n"


def the_params_tests_write() -> dict[str, dict]:
    """What the pipeline tests write as params.yaml (tests/test_pipeline_e2e.py, test_mlflow_ui_browser.py,
    test_evaluate.py, models/test_registry.py, ...): every one must pass the check the stages make first."""
    e2e = repo_params()
    e2e["models"]["binary"]["DAE_B_SMALL"] = "dae"
    e2e["DAE_B_SMALL"] = {**e2e["DAE_B"], "hidden": [32], "latent_dim": 4}
    e2e["preprocess"].update(steps=128, duration=3.5)
    e2e["eval"].update(settings=["in_distribution", "ood_modifier", "ood_direction", "loso"], workers=1)
    e2e["eval"]["in_distribution"]["seeds"] = 2
    e2e["eval"]["ood_modifier"]["words"], e2e["eval"]["ood_direction"]["words"] = ["greatly", "slightly"], ["up"]
    browser = repo_params()
    for name in {*browser["models"]["binary"], *browser["models"]["sbert"]} - {"DAE_B"}:
        del browser[name]
    browser["models"] = {"binary": {"DAE_B": "dae"}, "sbert": {}}
    browser["DAE_B"].update(epochs=3, latent_dim=8)
    browser["preprocess"]["steps"] = 64
    browser["tracking"].update(enabled=True, experiment="forcelang-ui", on_error="fail")
    evaluate = repo_params(epochs=6)
    evaluate["models"] = {"binary": {"SVM_KNN": "svm_knn", "DMLP_B": "dmlp"}, "sbert": {}}
    evaluate["train"].update(batched=True, device="cuda", precision="bf16", random_draws="lanes16")
    evaluate["SVM_KNN"].update(C=4, knn="phrase_mean", gamma=0.5)
    shipped = yaml.safe_load((REPO / "params.yaml").read_text())
    shipped["eval"].update(backend="dask", dask={"scheduler": "tcp://127.0.0.1:8786", "connect_timeout": 10})
    return {"e2e": e2e, "browser": browser, "evaluate": evaluate, "shipped with dask": shipped,
            "repo_params": repo_params(epochs=2)}


@pytest.mark.parametrize("name", list(the_params_tests_write()))
def test_the_params_the_tests_write_pass(name):
    check(the_params_tests_write()[name])


def test_sections_it_does_not_know_pass_and_every_problem_is_a_line_of_its_own(tmp_path, monkeypatch):
    params = {**repo_params(), "serve": {"port": 5001, "workers": "four"}, "notes": "free text"}
    check(params)  # a section for a tool or a newer stage: not this schema's to refuse
    params = with_value(with_value(with_value(params, "train.threads", 0), "data.on_invalid", "warn"),
                        "tracking.extra", True)
    with pytest.raises(ParamsError) as raised:
        check(params)
    assert raised.value.problems == [
        "params.yaml: data.on_invalid: expected one of fail, skip, got 'warn'",
        "params.yaml: train.threads: expected an integer >= 1, got 0",
        "params.yaml: tracking.extra: unknown key; tracking takes enabled, experiment, on_error"]
    write(tmp_path, params)
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["check-params"])
    assert result.exit_code == 1
    assert result.stderr.splitlines() == [f"error: {p}" for p in raised.value.problems] + [
        "3 problem(s) in params.yaml"]


@pytest.mark.parametrize("key, value, words", [
    ("models.binary.DAE_X", "dae", "DAE_X: missing (models.binary declares DAE_X: dae"),
    ("models.sbert.GRU_S", "gru", "models.sbert.GRU_S: expected an architecture"),
    ("models.sbert.DAE_B", "dae", "models.sbert.DAE_B: declared twice (also under models.binary)"),
    ("models.onehot", {}, "models.onehot: unknown key; models takes binary, sbert"),
    ("DAE_S.contrastive", "hinge", "DAE_S.contrastive: expected one of infonce, margin, got 'hinge'"),
    ("DMLP_B.hidden", [512, 0], "DMLP_B.hidden: expected a list of integers >= 1, got [512, 0]"),
    ("SVM_KNN.gamma", "wide", "SVM_KNN.gamma: expected one of scale, auto or a number > 0, got 'wide'"),
    ("tracking.enabled", "on", "tracking.enabled: expected true or false, got 'on'"),
    ("translate.savgol_window", 32, "translate.savgol_window: expected an odd integer above"),
    ("eval.dask.scheduler", "localhost", "eval.dask.scheduler: expected empty or a scheduler address"),
    ("paths", "reports", "paths: expected a section of trials, ingest_issues, "),
])
def test_each_problem_says_what_the_key_takes(key, value, words):
    with pytest.raises(ParamsError) as raised:
        check(with_value(repo_params(), key, value))
    assert len(raised.value.problems) == 1 and words in raised.value.problems[0], raised.value.problems


def test_a_models_section_is_its_architectures_init_read_from_the_source(tmp_path):
    """The hyperparameters, their annotations and defaults as MODEL.__init__ declares them, read without importing
    the module (no torch, scikit-learn or MLflow in a process that only checks params)."""
    import inspect

    from forcelang.models import NOT_HYPERPARAMETERS, Hyperparameter, _source_hyperparameters, architecture, params_key

    modules = sorted(p.stem for p in (REPO / "forcelang" / "models").glob("*.py") if "\nMODEL = " in p.read_text())
    assert modules == ["axis", "dae", "dmlp", "svm_knn"]
    for module in modules:
        init = architecture(module).__init__
        hints = typing.get_type_hints(init, include_extras=True)
        declared = {params_key(n): Hyperparameter(params_key(n), hints[n], p.default is inspect.Parameter.empty,
                                                  None if p.default is inspect.Parameter.empty else p.default)
                    for n, p in inspect.signature(init).parameters.items() if n not in NOT_HYPERPARAMETERS}
        assert _source_hyperparameters(REPO / "forcelang" / "models" / f"{module}.py") == declared
    code = ("import sys; from forcelang.params_schema import load; load('params.yaml'); "
            "print(sorted(m for m in ('torch', 'sklearn', 'mlflow', 'sentence_transformers') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stderr


def test_the_choices_it_holds_are_the_codes():
    """train's and mlflow_models' choices live in modules that import torch and MLflow; the schema's are theirs."""
    from forcelang import mlflow_model, pool
    from forcelang.models import training

    assert params_schema.PRECISION_SETTINGS == training.PRECISION_SETTINGS
    assert params_schema.RANDOM_DRAWS == tuple(training.RANDOM_DRAWS)
    assert params_schema.DEVICE_SETTINGS == training.DEVICE_SETTINGS
    assert params_schema.MLFLOW_ENCODERS == mlflow_model.ENCODERS
    for address in ("tcp://10.0.0.5:8786", "tcp://[::1]:8786", "tcp://host", "10.0.0.5:8786", "tcp://a b:1"):
        params = with_value(repo_params(), "eval.dask.scheduler", address)
        assert _passes(params) == bool(pool._ADDRESS.fullmatch(address)), address


def _passes(params: dict) -> bool:
    try:
        check(params)
    except ParamsError:
        return False
    return True


def test_make_model_names_the_keys_as_params_yaml_spells_them():
    from forcelang.models import make_model
    from forcelang.phrases import BinaryVector

    params = with_value(repo_params(), "DAE_B.lamda", 0.01)
    with pytest.raises(ValueError, match=r"unknown keys \['lamda'\]; it takes \[.*'lambda', 'latent_dim'") as raised:
        make_model(params, "DAE_B", phrase_vectors=BinaryVector.for_data("data_words", [("", "up")]))
    assert "lambda_" not in str(raised.value)

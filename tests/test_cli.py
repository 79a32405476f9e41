"""The ``forcelang`` command's help and error handling: every command's help reads as click's plain help does; a
user error is one ``error:`` line per problem on stderr (what, where, what to do) and exit code 1, a usage error
exit code 2, and only a bug a traceback, a plain one.

Each command is driven with bad input through typer's CliRunner; describe of a bad CSV with a trained model is in
``tests/test_translate.py``, add-participant's refusals in ``tests/test_participants.py``."""

from __future__ import annotations

import itertools
import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import typer
import yaml
from typer.testing import CliRunner

from conftest import REPO, repo_params
from forcelang.cli import app, user_error_lines


def _run(*args: str):
    return CliRunner().invoke(app, list(args))


def _one_line(result, code: int, *facts: str) -> str:
    """The single stderr line of a failed command, after checking its exit code and the facts it names."""
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    [line] = result.stderr.splitlines()
    for fact in facts:
        assert fact in line, line
    return line


@pytest.fixture
def project(tmp_path: Path) -> Path:
    """A project folder with the repository's params.yaml and an empty models/."""
    shutil.copy(REPO / "params.yaml", tmp_path / "params.yaml")
    (tmp_path / "models").mkdir()
    return tmp_path


HELP_COMMANDS = [[]] + [[name] for name in typer.main.get_command(app).commands]
#: What typer's own rendering would show: reST or Markdown backticks, Rich's panels, ``<bool>`` / ``<list[Path]>``
#: type columns, ``{out}`` arguments.
NOT_CLICK_HELP = re.compile(r"`|[╭│╰]|<(bool|str|int|float|path|file|list\[)|\{\w+\}")


def _section(text: str, title: str) -> list[str]:
    """The lines of help section ``title`` ("Options:", "Arguments:"), up to the next blank line."""
    lines = text.splitlines()
    if f"{title}:" not in lines:
        return []
    start = lines.index(f"{title}:") + 1
    return list(itertools.takewhile(str.strip, lines[start:]))


@pytest.mark.parametrize("command", HELP_COMMANDS, ids=lambda c: " ".join(c) or "forcelang")
def test_help_reads_as_click_help(command):
    """Plain text, upper-case argument names in the usage line and the argument list, a type after each option
    that takes a value and none after a flag."""
    result = CliRunner().invoke(app, [*command, "--help"], prog_name="forcelang", terminal_width=100)
    assert result.exit_code == 0, result.output
    text = result.output
    assert not NOT_CLICK_HELP.search(text), NOT_CLICK_HELP.search(text)
    usage = text.splitlines()[0].split()
    assert usage[:2 + len(command)] == ["Usage:", "forcelang", *command], usage
    pieces = usage[2 + len(command):]
    assert pieces[0] == "[OPTIONS]", usage
    for piece in pieces[1:]:
        assert re.fullmatch(r"\[?[A-Z][A-Z0-9_]*( \[ARGS\])?\]?(\.\.\.)?", piece), usage
    for row in _section(text, "Arguments"):
        if not row.startswith("    "):  # not a continuation line
            assert re.match(r"  [A-Z][A-Z0-9_]*(\.\.\.)?  ", row), row
    group = typer.main.get_command(app)
    shown = group.commands[command[0]] if command else group
    params = {opt: p for p in shown.get_params(typer.Context(shown)) for opt in p.opts}  # --help included
    rows = [row for row in _section(text, "Options") if row.lstrip().startswith("-")]
    assert rows, text
    for row in rows:
        words = re.split(r"\s{2,}", row.strip())[0].replace(",", "").split()
        names, metavar = [w for w in words if w.startswith("-")], [w for w in words if not w.startswith("-")]
        param = params[names[-1]]
        if param.is_flag or param.count:
            assert metavar == [], row
        else:
            assert len(metavar) == 1 and re.fullmatch(r"[A-Z]+", metavar[0]), row


def test_import_pickles_of_a_bad_pickle_is_one_line(tmp_path):
    src = tmp_path / "release"
    src.mkdir()
    (src / "0__0.pkl").write_bytes(pickle.dumps({"user_id": 0})[:9])
    result = _run("import-pickles", str(src), str(tmp_path / "raw"))
    line = _one_line(result, 1, f"error: {src / '0__0.pkl'}: not a loadable trial pickle", "nothing was written")
    assert line.startswith("error: ")
    assert not (tmp_path / "raw").exists()


def test_import_pickles_of_a_folder_without_pickles_is_one_line(tmp_path):
    result = _run("import-pickles", str(tmp_path / "nowhere"), str(tmp_path / "raw"))
    _one_line(result, 1, str(tmp_path / "nowhere"), "no pickle files: expected *.pkl trial files")


def test_several_problems_are_an_error_line_each_and_a_count(tmp_path):
    src = tmp_path / "release"
    src.mkdir()
    for name in ("a.pkl", "b.pkl"):
        (src / name).write_bytes(b"junk")
    result = _run("import-pickles", str(src), str(tmp_path / "raw"))
    assert result.exit_code == 1 and "Traceback" not in result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 3
    assert lines[0].startswith(f"error: {src / 'a.pkl'}: not a loadable")
    assert lines[1].startswith(f"error: {src / 'b.pkl'}: ")
    assert lines[2] == "2 problem(s) importing pickles; nothing was written"


def _model_run(project: Path, tmp_path: Path, command: str, model: str):
    recording = tmp_path / "push.csv"
    recording.write_text("t,fx,fy,fz\n0,1,0,0\n0.1,1,0,0\n", encoding="utf-8")
    subject = str(recording) if command == "describe" else "move left"
    return _run(command, subject, "--model", model, "--models-dir", str(project / "models"))


@pytest.mark.parametrize("command", ["describe", "translate"])
@pytest.mark.parametrize("model, stage", [("DAE_B", "train_b"), ("DMLP_S", "train_s")])
def test_a_declared_model_not_trained_yet_is_one_line_naming_its_stage(project, tmp_path, command, model, stage):
    line = _one_line(_model_run(project, tmp_path, command, model), 1, str(project / "models" / model),
                     "no trained model", f"dvc repro {stage}@{model}")
    assert line.startswith("error: ")


@pytest.mark.parametrize("command", ["describe", "translate"])
def test_a_model_params_yaml_does_not_declare_is_one_line_listing_the_declared(project, tmp_path, command):
    models = yaml.safe_load((project / "params.yaml").read_text(encoding="utf-8"))["models"]
    declared = ", ".join(name for section in ("binary", "sbert") for name in models[section])  # SVM_KNN, ..., DAE_S
    line = _one_line(_model_run(project, tmp_path, command, "DAE_X"), 1)
    assert line == (f"error: DAE_X is not a model {project / 'params.yaml'} declares (declared: {declared}); "
                    "declare it under models: binary or models: sbert, or pick a declared one")
    assert "dvc repro" not in line


@pytest.mark.parametrize("command", ["describe", "translate"])
def test_no_params_yaml_here_is_a_one_line_usage_error(tmp_path, monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    result = _run(command, "anything")
    _one_line(result, 2, "no params.yaml in", str(tmp_path), "pass --models-dir")


URI = "models:/forcelang-DAE_S/latest"


@pytest.fixture
def no_store_settings(monkeypatch):
    for name in ("MLFLOW_TRACKING_URI", "MLFLOW_REGISTRY_URI", "DVC_ROOT"):
        monkeypatch.delenv(name, raising=False)


@pytest.mark.parametrize("command", ["describe", "translate"])
def test_a_model_uri_outside_a_project_is_one_line_and_writes_nothing(tmp_path, monkeypatch, no_store_settings,
                                                                     command):
    monkeypatch.chdir(tmp_path)
    result = _run(command, "push.csv" if command == "describe" else "move left", "--model", URI)
    _one_line(result, 1, "error: no forcelang project here", f"no dvc.yaml in {tmp_path} or above",
              "MLFLOW_TRACKING_URI is not set")
    assert list(tmp_path.iterdir()) == []  # no mlflow.db, no translations/


@pytest.mark.parametrize("setting", ["project", "MLFLOW_TRACKING_URI"])
def test_a_model_uri_of_a_store_that_does_not_exist_is_one_line_and_creates_none(tmp_path, monkeypatch,
                                                                                 no_store_settings, setting):
    monkeypatch.chdir(tmp_path)
    if setting == "project":
        (tmp_path / "dvc.yaml").write_text("stages: {}\n")
        store = tmp_path / "mlflow.db"
    else:
        store = tmp_path / "elsewhere" / "store.db"
        monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{store}")
    before = sorted(tmp_path.rglob("*"))
    line = _one_line(_run("translate", "move left", "--model", URI), 1, f"error: {URI}: ", f"store {store} does not "
                     "exist", "dvc repro")
    assert ("MLFLOW_TRACKING_URI's" in line) == (setting == "MLFLOW_TRACKING_URI")
    assert sorted(tmp_path.rglob("*")) == before


def test_validate_of_a_missing_folder_names_it(tmp_path):
    result = _run("validate", str(tmp_path / "absent"))
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert f"{tmp_path / 'absent'}: no such folder" in result.stderr


def test_simulate_needs_a_participant(tmp_path):
    result = _run("simulate", str(tmp_path / "out"), "-n", "0")
    assert result.exit_code == 2 and "Traceback" not in result.output
    text = " ".join(result.output.replace("│", " ").split())
    assert "Usage: " in text and "Invalid value for '--participants' / '-n'" in text and "equal to 1" in text
    assert not (tmp_path / "out").exists()


def test_simulate_into_a_file_is_one_line(tmp_path):
    (tmp_path / "out").write_text("a file\n")
    result = _run("simulate", str(tmp_path / "out"), "-n", "1")
    _one_line(result, 1, "error: ", str(tmp_path / "out"))


@pytest.mark.parametrize("text, facts", [
    ("train: [1, 2\n", ["not valid YAML", "fix the file"]),
    ("- 1\n- 2\n", ["expected a mapping of params sections"]),
    ("report: {title: two words}\n", ["report.title", "holds a space"]),
])
def test_exp_args_of_a_bad_file_is_one_line(tmp_path, text, facts):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text, encoding="utf-8")
    _one_line(_run("exp-args", str(bad)), 1, str(bad), *facts)


def test_exp_args_adds_the_keys_params_yaml_lacks(tmp_path, monkeypatch):
    """A model the file declares is new to params.yaml: DVC's `-S key=value` refuses a key that is not there,
    `++key=value` adds it; the keys params.yaml has are set plainly."""
    (tmp_path / "params.yaml").write_text("models:\n  sbert: {DAE_S: dae}\neval: {settings: [loso]}\n")
    overlay = tmp_path / "beyond.yaml"
    overlay.write_text("models:\n  sbert: {DAE_S: dae, AXIS_X: axis}\neval: {settings: [loso, ood_modifier]}\n")
    monkeypatch.chdir(tmp_path)
    result = _run("exp-args", str(overlay))
    assert result.exit_code == 0, result.output
    assert result.stdout.split() == ["-S", "models.sbert.DAE_S=dae", "-S", "++models.sbert.AXIS_X=axis",
                                     "-S", "eval.settings=[loso,ood_modifier]"]


def test_a_bug_is_not_a_user_error():
    assert user_error_lines(ZeroDivisionError("x")) is None
    assert user_error_lines(FileNotFoundError("models/X: no trained model")) == ["error: models/X: no trained model"]


def test_a_bug_prints_a_plain_traceback(tmp_path):
    """Not Rich's framed one: a plain traceback ending in the exception, exit code 1."""
    code = ("import forcelang.rawdata as r; r.validate_path = lambda path: 1 / 0; "
            "from forcelang.cli import main; main(['validate', 'x'])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "80"})
    assert done.returncode == 1
    assert done.stderr.startswith("Traceback (most recent call last):")
    assert done.stderr.rstrip().endswith("ZeroDivisionError: division by zero")
    assert "╭" not in done.stderr and "│" not in done.stderr


def test_a_broken_params_file_or_model_config_is_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "params.yaml").write_text("paths: [unclosed\n")
    result = CliRunner().invoke(app, ["translate", "move left"])
    assert result.exit_code == 1 and "params.yaml: not valid YAML" in result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(repo_params()))
    (tmp_path / "models" / "DAE_S").mkdir(parents=True)
    (tmp_path / "models" / "DAE_S" / "config.json").write_text("{not json")
    result = CliRunner().invoke(app, ["translate", "move left", "--model", "DAE_S"])
    assert result.exit_code == 1 and "config.json: not a readable model config" in result.output
    assert "Traceback" not in result.output

"""``forcelang translate`` / ``describe`` and the ``ForceLanguage`` API, against small models trained here.

One module-wide project: 3 simulated participants, norm_stats.csv from the normalize step, and DAE_S and DAE_B
trained (300 epochs, hidden layers 128-64) and saved under ``models/`` beside a ``params.yaml``, as
``dvc repro train_{b,s}@MODEL`` leaves them.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from forcelang import io, sbert
from forcelang.cli import app
from forcelang.models import make_model, phrase_vectors, save_model
from forcelang.models.training import set_threads
from forcelang.phrases import PhraseTable, dataset_texts
from forcelang.preprocess import normalize, profiles
from forcelang.rawdata import RawDataError, load_raw
from forcelang.simulate import simulate_study
from forcelang.translate import ForceLanguage, median_scale
from conftest import with_packaged_encoder

REPO = Path(__file__).resolve().parents[1]
#: A tiny configuration of the pipeline's networks: the round trip needs a working model, not the paper's size.
#: ``slot_sum``: in 300 epochs DAE_B learns the phrases only with the slots' cross-entropies summed; the authors'
#: ``vector_mean`` divides them by the vector length against a force MSE in N·s (1024 epochs in the paper's runs).
TINY = {"epochs": 300, "hidden": [128, 64]}


@pytest.fixture(scope="module")
def project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    set_threads(1)  # as the train stage does
    root = tmp_path_factory.mktemp("project")
    params = with_packaged_encoder(io.load_params(REPO / "params.yaml"))
    # per-participant scaling (a variant): the API's mapping between scaled model units and newtons is under test
    params["preprocess"]["normalize"] = "max_abs"
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False), encoding="utf-8")
    simulate_study(root / "data" / "raw", participants=3, seed=0)
    table, _ = load_raw(root / "data" / "raw")
    normalized, stats = normalize(table, procedures=params["data"]["procedures"],
                                  method=params["preprocess"]["normalize"])
    io.write_csv(root / "data" / "interim" / "norm_stats.csv", stats)
    impulse, _, _, index = profiles(normalized, stats=stats, duration=params["preprocess"]["duration"],
                                    steps=params["preprocess"]["steps"])
    phrases = list(zip(index["modifier"], index["direction"]))
    name = params["embed"]["sbert_model"]
    table = PhraseTable.encode(sbert.load_encoder(name), extra_texts=dataset_texts(index), model=sbert.model_id(name))
    table.save_npz(root / params["paths"]["phrase_embeddings"])
    params["DAE_B"]["ce_scale"] = "slot_sum"
    for model in ("DAE_S", "DAE_B"):
        params[model].update(TINY)
        vectors = phrase_vectors(params, model, phrases, root / params["paths"]["phrase_embeddings"])
        translator = make_model(params, model, phrase_vectors=vectors)
        save_model(translator.fit(impulse, phrases), root / "models" / model)
    return root


def test_nonsense_text_gives_the_empty_phrase_and_zero_force(project, tmp_path):
    fl = ForceLanguage.load(project / "models", "DAE_S")
    result = fl.translate("I like apples.")
    assert result.phrase == ("", "") and result.phrase_text == "(empty phrase)"
    assert result.confidence == 1.0 and result.method == "compose"  # nothing in it names a direction
    assert result.force.shape == (256, 3) and result.impulse.shape == (256, 3)
    assert not result.force.any() and not result.impulse.any()
    assert result.t[0] == 0.0 and result.t[-1] == 4.0
    result.frame().to_csv(tmp_path / "still.csv", index=False)  # and back: no force, nothing to describe
    with pytest.raises(RawDataError, match=re.escape("no force: largest |F| 0 N within")):
        ForceLanguage.load(project / "models", "DAE_B").describe_csv(tmp_path / "still.csv")


def test_translate_cli_writes_a_profile_in_newtons_and_a_plot(project, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["translate", "move left", "I like apples.", "--models-dir",
                                      str(project / "models"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "'move left' -> Move left. ('', 'left') (compose, confidence 1.000)" in result.output
    assert sorted(p.name for p in out.iterdir()) == ["i-like-apples.csv", "i-like-apples.png", "move-left.csv",
                                                     "move-left.png"]
    left = pd.read_csv(out / "move-left.csv")
    assert list(left.columns) == ["t", "fx", "fy", "fz"] and len(left) == 256
    assert np.allclose(left["t"], np.linspace(0.0, 4.0, 256))
    # A left push, at a typical participant's strength: the median scale of norm_stats.csv (newtons).
    peak = left[["fx", "fy", "fz"]].abs().max()
    assert peak.idxmax() == "fx" and left["fx"].mean() < 0
    assert 0.2 * median_scale(project / "data/interim/norm_stats.csv") < peak["fx"]
    assert (out / "move-left.png").read_bytes().startswith(b"\x89PNG")


@pytest.mark.parametrize("text, direction", [("move left", "left"), ("push up", "up"), ("go forward", "forward")])
def test_describe_of_translate_output_returns_the_same_direction(project, tmp_path, text, direction):
    translated = ForceLanguage.load(project / "models", "DAE_S").translate(text)
    assert translated.phrase[1] == direction
    frame = translated.frame()
    irregular = frame.iloc[np.r_[0:100:3, 100:256:2]]  # another, uneven sampling of the same profile
    irregular.to_csv(tmp_path / "push.csv", index=False)
    fl = ForceLanguage.load(project / "models", "DAE_B")
    [description] = fl.describe_csv(tmp_path / "push.csv")
    assert description.phrase[1] == direction
    assert str(description).startswith(f"{tmp_path / 'push.csv'}: Move ")
    assert fl.describe(irregular["t"], irregular[["fx", "fy", "fz"]]) == description.phrase


def test_describe_reads_every_trial_of_a_raw_forces_csv(project):
    forces = project / "data" / "raw" / "p00" / "forces.csv"
    result = CliRunner().invoke(app, ["describe", str(forces), "--models-dir", str(project / "models")])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert len(lines) == 84
    assert lines[0].startswith(f"{forces} force_to_phrase trial 0: ")


def test_describe_reports_bad_files_with_file_row_and_column(project, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,fx,fy,fz\n0.0,0,0,0\n0.1,abc,0,0\n0.2,1,0,0\n0.2,1,0,0\n0.3,1,2\n", encoding="utf-8")
    missing = tmp_path / "missing.csv"
    missing.write_text("t,fx,fy\n0.0,1,2\n", encoding="utf-8")
    raw_layout = tmp_path / "forces.csv"
    raw_layout.write_text("procedure,trial,t,fx,fy,fz\nphrase_to_force,x,0.0,1,0,0\n", encoding="utf-8")
    result = CliRunner().invoke(app, ["describe", str(bad), str(missing), str(raw_layout), "--models-dir",
                                      str(project / "models")])
    assert result.exit_code == 1
    assert f"{bad}, row 3, column fx: expected a finite number, found 'abc'" in result.output
    assert f"{bad}, row 5, column t: time not strictly increasing: expected t > 0.2 (row 4), found 0.2" in result.output
    assert f"{bad}, row 6: expected 4 comma-separated fields (t,fx,fy,fz), found 3" in result.output
    assert f"{missing}, row 1, column fz: missing column 'fz'" in result.output
    assert f"{raw_layout}, row 2, column trial: expected an integer trial id, found 'x'" in result.output
    with pytest.raises(RawDataError, match="no such file"):
        ForceLanguage.load(project / "models", "DAE_B").describe_csv(tmp_path / "absent.csv")


_WRITES: list[str] | None = None  # what the audit hook saw written while _writes() was active
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC


def _audit(event: str, args: tuple) -> None:
    if _WRITES is None:
        return
    if event == "open" and ((isinstance(args[1], str) and set(args[1]) & set("wax+")) or args[2] & _WRITE_FLAGS):
        _WRITES.append(f"open {args[0]!s} {args[1] or args[2]}")
    elif event in ("os.mkdir", "os.rename", "os.remove", "os.symlink", "os.link"):
        _WRITES.append(f"{event} {args[0]!s}")


@contextlib.contextmanager
def _writes() -> Iterator[list[str]]:
    """Every file opened for writing and every folder made, renamed or removed by this process in the block."""
    global _WRITES
    if not getattr(sys.modules[__name__], "_audit_installed", False):
        sys.addaudithook(_audit)  # hooks cannot be removed: it stays, inert outside the block
        globals()["_audit_installed"] = True
    _WRITES = []
    try:
        yield _WRITES
    finally:
        _WRITES = None


def test_describe_names_the_users_file_and_row_and_writes_nothing(project, tmp_path):
    fl = ForceLanguage.load(project / "models", "DAE_B")
    recording = tmp_path / "my push.csv"
    recording.write_text("t,fx,fy,fz\n0.0,0,0,0\n0.1,1,0,0\n0.2,x,0,0\n0.3,1,0,0\n", encoding="utf-8")
    with _writes() as written, pytest.raises(RawDataError) as err:
        fl.describe_csv(recording)
    assert written == []
    [problem] = err.value.problems
    assert (problem.file, problem.row, problem.column) == (str(recording), 4, "fx")
    assert problem.message == "expected a finite number, found 'x'"
    assert str(err.value).splitlines()[0] == f"1 problem(s) in {recording}:"
    with _writes() as written:  # the hook does see writes
        (tmp_path / "probe.txt").write_text("x")
    assert written == [f"open {tmp_path / 'probe.txt'} w"]


def test_load_names_what_is_missing(project, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"dvc repro train_b@DMLP_B"):
        ForceLanguage.load(project / "models", "DMLP_B")
    bare = tmp_path / "models"
    shutil.copytree(project / "models" / "DAE_B", bare / "DAE_B")
    with pytest.raises(FileNotFoundError, match="norm_stats.csv"):
        ForceLanguage.load(bare, "DAE_B", params=project / "params.yaml")
    fl = ForceLanguage.load(bare, "DAE_B", params=project / "params.yaml", reference_scale=10.0)
    assert fl.reference_scale == 10.0


@pytest.mark.parametrize("samples, refused", [
    ("0.5,3,1,0\n", "too short: 1 sample(s) within [0.5, 4) s, expected at least 2"),
    ("0,2,0,0\n4.5,2,0,0\n", "too short: 1 sample(s) within [0, 4) s"),  # the second is past T
    ("0,0,0,0\n1,0,0,0\n2,0,0,0\n", "no force: largest |F| 0 N within [0, 4) s (at most 1e-06 N)"),
    ("0,1e-7,0,-1e-7\n1,0,5e-7,0\n2,0,0,0\n", "no force: largest |F| 5e-07 N"),
    ("0,0,0,0\n1,0,0,0\n2,9,9,9\n", "no force"),  # only the last sample pushes, and the end is set to rest
])
def test_describe_refuses_a_recording_too_short_or_without_force(project, tmp_path, samples, refused):
    recording = tmp_path / "rec.csv"
    recording.write_text("t,fx,fy,fz\n" + samples, encoding="utf-8")
    fl = ForceLanguage.load(project / "models", "DAE_B")
    with pytest.raises(RawDataError) as err:
        fl.describe_csv(recording)
    [problem] = err.value.problems
    assert problem.file == str(recording) and problem.message.startswith(refused), problem.message
    frame = pd.read_csv(recording)
    with pytest.raises(ValueError, match=refused.split(":")[0]):
        fl.describe(frame["t"], frame[["fx", "fy", "fz"]])
    result = CliRunner().invoke(app, ["describe", str(recording), "--models-dir", str(project / "models")])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.stderr.splitlines() == [f"error: {recording}: {problem.message}"]
    assert result.stdout == ""


def test_describe_names_the_trial_of_a_raw_forces_csv_without_force(project, tmp_path):
    forces = pd.read_csv(project / "data" / "raw" / "p00" / "forces.csv")
    first = (forces["procedure"] == "phrase_to_force") & (forces["trial"] == forces["trial"].min())
    forces.loc[first, ["fx", "fy", "fz"]] = 0.0
    path = tmp_path / "forces.csv"
    forces.to_csv(path, index=False)
    trial = int(forces["trial"].min())
    result = CliRunner().invoke(app, ["describe", str(path), "--models-dir", str(project / "models")])
    assert result.exit_code == 1 and "Traceback" not in result.output
    # the validator's plausibility check names it first: file, row, trial, what was expected
    [line] = result.stderr.splitlines()
    assert line.startswith(f"error: {path}, row ") and f"no force recorded in phrase_to_force trial {trial}" in line


def test_force_curve_is_the_configured_derivative_of_the_predicted_impulse(project):
    from forcelang.preprocess import predicted_force

    fl = ForceLanguage.load(project / "models", "DAE_S")
    assert fl.params["translate"]["differentiator"] == "savgol"  # the shipped default
    result = fl.translate("move left")
    impulse = result.impulse.T.reshape(1, -1)
    for differentiator in ("savgol", "difference"):
        options = {**fl.params["translate"], "differentiator": differentiator}
        expected = predicted_force(impulse, duration=4.0, options=options)[0].T
        fl.params["translate"]["differentiator"] = differentiator
        np.testing.assert_allclose(fl.translate("move left").force, expected, atol=1e-9)
    fl.params["translate"]["differentiator"] = "savgol"
    jump = np.abs(np.diff(result.force, axis=0)).mean()
    fl.params["translate"]["differentiator"] = "difference"
    assert jump < np.abs(np.diff(fl.translate("move left").force, axis=0)).mean()  # smoother than before


def test_move_it_to_the_right_never_pushes_left(project):
    fl = ForceLanguage.load(project / "models", "DAE_S")
    assert fl.method == "compose"  # the shipped translate.method
    result = fl.translate("move it to the right")
    assert result.phrase == ("", "right") and result.confidence == 1.0
    final = result.impulse[-1]  # J(T), N·s: the push as a whole
    assert final[0] > 0 and abs(final[0]) > max(abs(final[1]), abs(final[2]))
    left = fl.translate("move it to the left").impulse[-1]
    assert left[0] < 0


def test_a_refused_command_raises_and_becomes_no_force(project):
    from forcelang.translate import CommandRefused

    fl = ForceLanguage.load(project / "models", "DAE_S")
    with pytest.raises(CommandRefused, match=r"^'left and right': refused \(confidence 1.000\): contradicts itself"):
        fl.translate("left and right")
    each = fl.translate_each(["push it", "go up and left"])
    assert isinstance(each[0], CommandRefused) and "no direction" in each[0].reason
    assert each[1].phrase == ("", "left-up")


def test_translate_cli_refuses_in_one_line_and_translates_the_rest(project, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["translate", "move it up and down", "lift it a bit", "--models-dir",
                                      str(project / "models"), "--out", str(out)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.stderr.splitlines() == ["error: 'move it up and down': refused (confidence 1.000): contradicts "
                                          "itself: 'up', 'down' name opposite directions (down and up)"]
    assert result.stdout.startswith("'lift it a bit' -> Move slightly up. ('slightly', 'up') (compose, confidence")
    assert sorted(p.name for p in out.iterdir()) == ["lift-it-a-bit.csv", "lift-it-a-bit.png"]


def test_nearest_phrase_is_the_papers_mapping_with_its_cosine(project):
    from forcelang.phrases import open_vocabulary

    fl = ForceLanguage.load(project / "models", "DAE_S")
    fl.params["translate"]["method"] = "nearest_phrase"
    texts = ["push it sharply to the left", "left and right", "I like apples."]
    expected = open_vocabulary(texts, encoder=fl.encoder(), table=fl.phrase_table(),
                               sigma=fl.params["translate"]["sigma"])
    results = fl.translate_many(texts)  # it refuses nothing
    assert [r.phrase for r in results] == [p for p, _ in expected]
    assert [r.confidence for r in results] == pytest.approx([max(s, 0.0) for _, s in expected])
    assert {r.method for r in results} == {"nearest_phrase"}

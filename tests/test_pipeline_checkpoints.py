"""``dvc repro`` never leaves a stale or silently wrong result: an edit to the code refits every split of an
evaluation, and a stage killed with SIGKILL at a point of its run resumes to exactly the outputs of an uninterrupted
run, without refitting the splits it had finished.

One tiny simulated study (2 participants, 3 in-distribution seeds, 200 epochs, MiniLM) is prepared once up to the
splits and the embeddings; each test works in its own copy of it. The killed runs are compared with uninterrupted
runs of the same stages in another copy, so DVC's run cache cannot hand back the reference outputs.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import psutil
import pytest
import yaml

from conftest import copy_project, repo_params
from forcelang import io, vocab

BIN = Path(sys.executable).parent
SETTING = "in_distribution"
EVAL_B, EVAL_S, TRAIN = f"evaluate_b@{SETTING}-DMLP_B", f"evaluate_s@{SETTING}-DMLP_S", "train_b@DMLP_B"
UPSTREAM = [f"splits@{SETTING}", "embed", "embed_words"]

pytestmark = pytest.mark.slow


def env() -> dict[str, str]:
    return {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "FORCELANG_QUIET": "1"}


def dvc(root: Path, *args: str) -> str:
    done = subprocess.run([str(BIN / "dvc"), *args], cwd=root, env=env(), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, f"dvc {' '.join(args)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout + done.stderr


def ran(output: str, stage: str) -> bool:
    return f"Running stage '{stage}'" in output


def eval_dir(root: Path, model: str) -> Path:
    return root / "reports" / "eval" / SETTING / model


def checkpoint_dir(root: Path, model: str) -> Path:
    """The stage's checkpoint store (params.yaml paths.checkpoints), outside its DVC output."""
    return root / ".checkpoints" / SETTING / model


def clone(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest, symlinks=True)
    return dest


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> Path:
    """A project copy with the study simulated and every stage the evaluations and train_b read reproduced."""
    from forcelang.simulate import simulate_study

    params = repo_params(epochs=200)
    params["eval"].update(settings=[SETTING], workers=1)
    params["eval"][SETTING]["seeds"] = 3
    root = copy_project(tmp_path_factory.mktemp("ckpt") / "prepared", params=params)
    simulate_study(root / "data" / "raw", participants=2, seed=0)
    dvc(root, "repro", *UPSTREAM)
    return root


@pytest.fixture(scope="module")
def reference(prepared, tmp_path_factory) -> Path:
    """The three stages the fault injection kills, run without interruption."""
    root = clone(prepared, tmp_path_factory.mktemp("ckpt") / "reference")
    dvc(root, "repro", EVAL_B, EVAL_S, TRAIN)
    return root


def test_code_edit_reruns_the_stage_and_refits_every_split(prepared, tmp_path):
    """The reported bug: an edit to forcelang/metrics.py reran the stage, which reused every checkpoint and reported
    the old FPAcc."""
    root = clone(prepared, tmp_path / "p")
    stage = f"evaluate_b@{SETTING}-SVM_KNN"
    assert ran(dvc(root, "repro", stage), stage)
    before = pd.read_parquet(eval_dir(root, "SVM_KNN") / "splits.parquet")
    checkpoints = checkpoint_dir(root, "SVM_KNN")
    keys = {p.name: json.loads(p.read_text())["key"] for p in checkpoints.glob("*.json")}
    assert sorted(keys) == ["seed00.json", "seed01.json", "seed02.json"]

    metrics_py = root / "forcelang" / "metrics.py"
    code = metrics_py.read_text()
    line = "    return np.mean((pred - true) ** 2, axis=1)\n"
    assert code.count(line) == 1
    metrics_py.write_text(code.replace(line, line.replace("axis=1)", "axis=1) + 1000.0")))

    assert ran(dvc(root, "repro", stage), stage)
    after = pd.read_parquet(eval_dir(root, "SVM_KNN") / "splits.parquet")
    assert {p.name: json.loads(p.read_text())["key"] for p in checkpoints.glob("*.json")}.keys() == keys.keys()
    assert all(json.loads((checkpoints / n).read_text())["key"] != k for n, k in keys.items())  # all refitted
    fp = before["metric"] == "FPAcc"
    np.testing.assert_allclose(after.loc[fp, "value"], before.loc[fp, "value"] + 1000.0, rtol=1e-12)
    pd.testing.assert_frame_equal(after[~fp], before[~fp])


def watch_and_kill(root: Path, stage: str, module: str, when) -> None:
    """Run ``dvc repro stage`` in a new session; once ``when(root, seconds since the stage's process started)`` is
    true while that process is alive, SIGKILL the whole process group and wait until every process is gone."""
    log = open(root / "killed.log", "w")
    proc = subprocess.Popen([str(BIN / "dvc"), "repro", stage], cwd=root, env=env(), stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    started, deadline = None, time.monotonic() + 120
    try:
        while True:
            assert proc.poll() is None, f"dvc repro {stage} ended before the kill:\n{(root / 'killed.log').read_text()}"
            assert time.monotonic() < deadline, "the stage never reached the kill point"
            family = psutil.Process(proc.pid).children(recursive=True)
            running = [p for p in family if module in " ".join(p.cmdline())] if family else []
            if running and started is None:
                started = time.monotonic()
            if started is not None and running and when(root, time.monotonic() - started):
                break
            time.sleep(0.01)
        family = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None and started is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        log.close()
    gone, alive = psutil.wait_procs(family, timeout=10)
    assert not alive, f"still running after SIGKILL: {alive}"
    # what a user finds after the kill: DVC's lock still names the dead dvc process
    assert str(proc.pid) in (root / ".dvc" / "tmp" / "rwlock").read_text()


def first_checkpoint(model: str):
    return lambda root, _seconds: any(checkpoint_dir(root, model).glob("*.json"))


@pytest.mark.parametrize("stage, model", [(EVAL_B, "DMLP_B"), (EVAL_S, "DMLP_S")])
def test_evaluation_killed_after_its_first_split_resumes_to_the_uninterrupted_outputs(
        stage, model, prepared, reference, tmp_path):
    root = clone(prepared, tmp_path / "p")
    watch_and_kill(root, stage, "stages.evaluate", first_checkpoint(model))
    checkpoints = checkpoint_dir(root, model)
    finished = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in checkpoints.glob("*.json")}
    assert 1 <= len(finished) < 3, f"the kill should fall between splits, found {sorted(finished)}"
    assert not (eval_dir(root, model) / "splits.parquet").exists()

    out = dvc(root, "repro", stage)  # what a user types; DVC drops the dead process from its lock itself
    assert ran(out, stage) and "had been killed" in out
    for name, (mtime, content) in finished.items():
        assert (checkpoints / name).stat().st_mtime_ns == mtime and (checkpoints / name).read_bytes() == content
    assert len(list(checkpoints.glob("*.json"))) == 3
    for name in ("splits.parquet", "trials.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(eval_dir(root, model) / name),
                                      pd.read_parquet(eval_dir(reference, model) / name))
    got, want = io.load_npz(eval_dir(root, model) / "predictions.npz"), io.load_npz(eval_dir(reference, model) /
                                                                                    "predictions.npz")
    assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)
    assert json.loads(dvc(root, "status", "--json", stage)) == {}


def test_training_killed_at_a_random_point_reruns_to_the_uninterrupted_model(prepared, reference, tmp_path):
    from forcelang.models import load_model

    root = clone(prepared, tmp_path / "p")
    delay = random.Random(20261215).uniform(0.5, 2.0)  # seconds into the stage's run (imports, fit, save)
    watch_and_kill(root, TRAIN, "stages.train", lambda _root, seconds: seconds >= delay)
    assert not (root / "models" / "DMLP_B" / "config.json").exists()

    out = dvc(root, "repro", TRAIN)
    assert ran(out, TRAIN)
    got, want = load_model(root / "models" / "DMLP_B"), load_model(reference / "models" / "DMLP_B")
    impulse = io.load_npz(root / "data" / "processed" / "profiles.npz")["impulse"]
    np.testing.assert_array_equal(got.phrase_to_force(vocab.MVV_PHRASES), want.phrase_to_force(vocab.MVV_PHRASES))
    assert got.force_to_phrase(impulse) == want.force_to_phrase(impulse)
    assert yaml.safe_load((root / "dvc.lock").read_text())["stages"][TRAIN]["outs"] == \
        yaml.safe_load((reference / "dvc.lock").read_text())["stages"][TRAIN]["outs"]

"""``dvc repro`` of ingest -> normalize -> resample in a temporary copy of the repository.

Checks the outputs, that a second repro runs nothing, and that a params change (a path included) reruns exactly
the stages that read it (dvc.yaml's deps/params are truthful).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from forcelang import io
from forcelang.simulate import simulate_study
from conftest import copy_project, repo_params

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TARGETS = ["ingest", "normalize", "resample"]

pytestmark = pytest.mark.slow


@pytest.fixture
def repo_copy(tmp_path: Path) -> Path:
    copy = copy_project(tmp_path / "repo", params=repo_params())  # tracking off: MLflow stays out of this test
    simulate_study(copy / "data" / "raw", participants=2, seed=0)
    return copy


def set_params(copy: Path, changes: dict[tuple[str, str], object]) -> None:
    params = io.load_params(copy / "params.yaml")
    for (section, key), value in changes.items():
        params[section][key] = value
    (copy / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False), encoding="utf-8")


def dvc(copy: Path, *args: str) -> str:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "FORCELANG_QUIET": "1"}
    done = subprocess.run(
        [str(BIN / "dvc"), *args], cwd=copy, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, f"dvc {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout + done.stderr


def ran(output: str) -> set[str]:
    return {stage for stage in TARGETS if f"Running stage '{stage}'" in output}


def test_repro_then_noop_then_only_touched_stages(repo_copy: Path):
    raw_before = {p: p.read_bytes() for p in (repo_copy / "data" / "raw").rglob("*.csv")}

    assert ran(dvc(repo_copy, "repro", *TARGETS)) == set(TARGETS)
    arrays = io.load_npz(repo_copy / "data/processed/profiles.npz")
    index = pd.read_parquet(repo_copy / "data/processed/index.parquet")
    n = 2 * 42  # two participants' phrase_to_force trials (data.procedures default)
    assert arrays["impulse"].shape == (n, 768) and arrays["impulse"].dtype == np.float32
    assert arrays["force"].shape == (n, 3, 256) and arrays["t"].shape == (256,)
    assert len(index) == n and set(index["procedure"]) == {"phrase_to_force"}
    stats = pd.read_csv(repo_copy / "data/interim/norm_stats.csv")
    assert list(stats.columns) == ["participant", "method", "scale"] and len(stats) == 2
    assert (repo_copy / "data/interim/trials.parquet").is_file()

    assert ran(dvc(repo_copy, "repro", *TARGETS)) == set()
    assert "up to date" in dvc(repo_copy, "status", *TARGETS)

    set_params(repo_copy, {("preprocess", "steps"): 128})
    assert ran(dvc(repo_copy, "repro", *TARGETS)) == {"resample"}
    assert io.load_npz(repo_copy / "data/processed/profiles.npz")["impulse"].shape == (n, 384)

    set_params(repo_copy, {("data", "procedures"): ["phrase_to_force", "force_to_phrase"]})
    assert ran(dvc(repo_copy, "repro", *TARGETS)) == {"normalize", "resample"}
    assert len(pd.read_parquet(repo_copy / "data/processed/index.parquet")) == 2 * n

    # a path is a param too: moving the normalized table reruns its writer and its reader, which find it there
    set_params(repo_copy, {("paths", "normalized"): "data/elsewhere/normalized.parquet"})
    assert ran(dvc(repo_copy, "repro", *TARGETS)) == {"normalize", "resample"}
    assert (repo_copy / "data/elsewhere/normalized.parquet").is_file()

    assert {p: p.read_bytes() for p in (repo_copy / "data" / "raw").rglob("*.csv")} == raw_before


def test_dvc_reads_yaml_with_libyaml() -> None:
    """DVC parses params.yaml once per stage and dvc.lock on every call: with ruamel's pure-Python parser a no-op
    `dvc repro` of the full protocol took 2.4-3.0 s, with libyaml's (ruamel.yaml.clib) 1.8 s (bench/bench_noop.py)."""
    from ruamel.yaml import YAML
    from ruamel.yaml.main import CParser

    assert CParser is not None, "ruamel.yaml.clib is not installed: `pip install -e .` installs it"
    assert YAML(typ="safe").Parser is CParser

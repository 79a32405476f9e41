"""``eval.backend: dask``: on a LocalCluster the pool starts (127.0.0.1) and on a running scheduler given by its
``tcp://`` address, the same per-split metrics, trials, predictions and checkpoint arrays as loky; Dask workers read
and write no file; finished splits are kept when a later one fails; mistyped params and a dead scheduler fail
clearly, the latter within ``eval.dask.connect_timeout``."""

from __future__ import annotations

import copy
import socket
import time

import numpy as np
import pandas as pd
import pytest
import yaml
from distributed import Client, LocalCluster

from conftest import REPO
from forcelang import io
from forcelang.checkpoints import ARRAYS as CHECKPOINT_ARRAYS
from forcelang.evaluate import evaluate_setting
from forcelang.protocol import ProtocolProgress
from forcelang.splits import make_splits
from test_evaluate import data, tiny_params  # noqa: F401 (data: the fixture of a tiny study)

SETTING = "in_distribution"


def with_backend(backend: str, scheduler: str = "", connect_timeout: float = 10) -> dict:
    params = tiny_params()
    params["eval"]["backend"] = backend
    params["eval"]["dask"] = {"scheduler": scheduler, "connect_timeout": connect_timeout}
    return params


def evaluate(data, out, model, params, *, workers=2, splits=None, **kwargs):
    inputs, index = data
    splits = splits or make_splits(index, SETTING, seed=0, options={"seeds": 3, "test_fraction": 0.2})
    return evaluate_setting(SETTING, model, splits=splits, params=params, inputs=inputs, out_dir=out,
                            workers=workers, progress=False, **kwargs)


def assert_same_outputs(a, b) -> None:
    """Two evaluation folders hold the same tables, predictions and checkpoints (all but the fit times)."""
    for name in ("splits.parquet", "trials.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(a / name), pd.read_parquet(b / name))
    got, want = io.load_npz(a / "predictions.npz"), io.load_npz(b / "predictions.npz")
    assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)
    stems = sorted(p.stem for p in (a / "checkpoints").glob("*.json"))
    assert stems == sorted(p.stem for p in (b / "checkpoints").glob("*.json")) and len(stems) == 3
    for stem in stems:
        got, want = (io.load_npz(d / "checkpoints" / f"{stem}.npz") for d in (a, b))
        assert set(got) == set(CHECKPOINT_ARRAYS) and all(np.array_equal(got[k], want[k]) for k in CHECKPOINT_ARRAYS)
        records = [io.read_json(d / "checkpoints" / f"{stem}.json") for d in (a, b)]
        same = [{k: v for k, v in r.items() if k not in ("fit_seconds", "npz_sha256")} for r in records]
        assert same[0] == same[1]


@pytest.fixture(scope="module")
def cluster():
    """A running Dask scheduler with two one-thread worker processes, as `dask scheduler` + `dask worker` give."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as running, \
            Client(running, set_as_default=False) as client:
        client.run(forbid_files)
        yield running, client


def _refuse(*args, **kwargs):
    raise AssertionError("a Dask worker read or wrote a file")


def forbid_files() -> None:
    """Run in each worker (``Client.run``): reading the inputs or writing an output there fails."""
    import forcelang.evaluate

    forcelang.evaluate._load_data = _refuse
    for name in ("save_npz", "write_json", "write_parquet"):
        setattr(forcelang.evaluate.io, name, _refuse)


def test_local_cluster_gives_the_outputs_of_loky(data, tmp_path):
    """The pool's own LocalCluster (eval.dask.scheduler empty), on a neural model that reads the phrase table."""
    model = "DAE_S"
    loky = evaluate(data, tmp_path / "loky", model, with_backend("loky"), workers=1)  # in this process: no spawn
    protocol = ProtocolProgress(done=0, total=3, other_seconds=0.0)
    dask = evaluate(data, tmp_path / "dask", model, with_backend("dask"), protocol=protocol)
    assert dask.fitted == loky.fitted == ["seed00", "seed01", "seed02"]
    pd.testing.assert_frame_equal(dask.split_means, loky.split_means)
    assert_same_outputs(tmp_path / "dask", tmp_path / "loky")
    again = evaluate(data, tmp_path / "dask", model, with_backend("loky"))  # a backend switch refits nothing
    assert again.reused == ["seed00", "seed01", "seed02"]


@pytest.mark.parametrize("model", ["SVM_KNN", "DMLP_B"])
def test_running_scheduler_by_address_gives_the_outputs_of_loky_workers_touch_no_file(data, tmp_path, cluster,
                                                                                       model):
    running, client = cluster
    address = running.scheduler_address
    assert address.startswith("tcp://127.0.0.1:")
    evaluate(data, tmp_path / "loky", model, with_backend("loky"), workers=1)
    summary = evaluate(data, tmp_path / "dask", model, with_backend("dask", scheduler=address))
    assert summary.fitted == ["seed00", "seed01", "seed02"]
    assert_same_outputs(tmp_path / "dask", tmp_path / "loky")
    assert len(client.nthreads()) == 2  # the stage left the cluster running


@pytest.mark.parametrize("backend", ["fork", "loky", "dask"])
def test_a_failed_split_keeps_the_splits_that_finished(data, tmp_path, backend):
    splits = make_splits(data[1], SETTING, seed=0, options={"seeds": 2, "test_fraction": 0.2})
    bad = {**copy.deepcopy(splits[0]), "name": "bad", "test": [999]}
    with pytest.raises(ValueError, match=r"split 'bad': rows \[999\] are not in index.parquet"):
        evaluate(data, tmp_path, "SVM_KNN", with_backend(backend), workers=1, splits=[*splits, bad])
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "seed00.json", "seed00.npz", "seed01.json", "seed01.npz"]
    assert evaluate(data, tmp_path, "SVM_KNN", with_backend(backend), splits=splits).reused == ["seed00", "seed01"]


def other_code(on: bool) -> None:
    """Run in each worker: its forcelang source hashes to another value (``on``), or to its own again."""
    import forcelang.checkpoints as checkpoints

    if on:
        checkpoints._own_code_hash, checkpoints._process_code_hash = checkpoints._process_code_hash, lambda: "f" * 64
    else:
        checkpoints._process_code_hash = checkpoints._own_code_hash


def test_a_worker_with_other_forcelang_code_refuses_to_fit(data, tmp_path, cluster):
    running, client = cluster
    client.run(other_code, True)
    try:
        with pytest.raises(RuntimeError, match="runs other forcelang code .* than the stage"):
            evaluate(data, tmp_path, "SVM_KNN", with_backend("dask", scheduler=running.scheduler_address))
    finally:
        client.run(other_code, False)
    assert not list((tmp_path / "checkpoints").glob("*"))  # no checkpoint, nor its folder


@pytest.mark.parametrize("key, value, message", [
    ("backend", "daks", "eval.backend must be one of fork, loky, dask, got 'daks'"),
    ("scheduler", "localhost:8786", "eval.dask.scheduler must be empty .* or a scheduler address tcp://HOST:PORT, "
                                    "got 'localhost:8786'"),
    ("connect_timeout", 0, "eval.dask.connect_timeout must be a positive number of seconds, got 0"),
    ("dask", {"schedular": ""}, "eval.dask: expected the keys scheduler, connect_timeout"),
])
def test_mistyped_backend_params_fail_before_any_work(data, tmp_path, key, value, message):
    params = with_backend("loky")
    section = params["eval"] if key in ("backend", "dask") else params["eval"]["dask"]
    section[key] = value
    with pytest.raises(ValueError, match=message):
        evaluate(data, tmp_path / "out", "SVM_KNN", params)
    assert not (tmp_path / "out").exists()


def test_dead_scheduler_fails_fast_naming_the_address(data, tmp_path):
    with socket.socket() as probe:  # a port nothing listens on
        probe.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{probe.getsockname()[1]}"
    start = time.monotonic()
    with pytest.raises(ConnectionError, match=f"no Dask scheduler answered at {address} within 1 s"):
        evaluate(data, tmp_path, "SVM_KNN", with_backend("dask", scheduler=address, connect_timeout=1))
    assert time.monotonic() - start < 10


def test_backend_params_are_not_result_params():
    """Like eval.workers, eval.backend and eval.dask are in no stage's params: switching reruns no fit."""
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    listed = [p for stage in stages.values() for p in stage.get("params", []) if isinstance(p, str)]
    assert not [p for p in listed if p == "eval" or p.startswith(("eval.workers", "eval.backend", "eval.dask"))]

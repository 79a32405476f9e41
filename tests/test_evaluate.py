"""Evaluation: outputs of a tiny run, N·s scoring, checkpoint reuse/invalidation (code included), damaged
checkpoints, worker-count independence."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import repo_params
from forcelang import io, metrics, vocab
from forcelang.checkpoints import code_hash, split_key
from forcelang.evaluate import Inputs, evaluate_setting, split_seed
from forcelang.protocol import ProtocolProgress
from forcelang.models import batched
from forcelang.phrases import PhraseTable, metric_words
from forcelang.splits import make_splits


@pytest.fixture
def data(tmp_path) -> tuple[Inputs, pd.DataFrame]:
    rng = np.random.default_rng(0)
    n = 40
    direction = rng.choice(["left", "up", "forward-left"], size=n)
    modifier = rng.choice(["", "slightly", "greatly"], size=n)
    ramp = np.arange(1, 257) / 256
    finals = np.stack([vocab.direction_vector(d) for d in direction]) * rng.uniform(0.5, 1.5, size=(n, 1))
    impulse = (finals[:, :, None] * ramp).reshape(n, 768).astype(np.float32)
    index = pd.DataFrame({
        "row": np.arange(n), "participant": [f"p{i % 2}" for i in range(n)], "procedure": "phrase_to_force",
        "trial": np.arange(n) // 2, "phrase": "", "modifier": modifier, "direction": direction,
        "scale": [2.0 if i % 2 else 10.0 for i in range(n)],
    })
    io.save_npz(tmp_path / "profiles.npz", impulse=impulse)
    io.write_parquet(tmp_path / "index.parquet", index)
    words = metric_words()
    table_vectors = rng.normal(size=(len(words), 6)).astype(np.float32)
    io.save_npz(tmp_path / "words.npz", word=np.array(words), vector=table_vectors, model=np.array("random"),
                direction_join=np.array("space"))
    PhraseTable(phrases=vocab.MVV_PHRASES, vectors=rng.normal(size=(235, 6)), model="random").save_npz(
        tmp_path / "phrases.npz")
    inputs = Inputs(profiles=tmp_path / "profiles.npz", index=tmp_path / "index.parquet",
                    words=tmp_path / "words.npz", phrase_table=tmp_path / "phrases.npz")
    return inputs, index


def tiny_params() -> dict:
    """The shipped params with two-epoch, one-hidden-layer nets."""
    params = repo_params(epochs=2)
    for name in ("DMLP_B", "DAE_S"):
        params[name]["hidden"] = [8]
    params["DAE_S"]["latent_dim"] = 4
    params["train"]["threads"] = 1
    return params


PARAMS = tiny_params()


def with_svm_c(c: float) -> dict:
    params = tiny_params()
    params["SVM_KNN"]["C"] = c
    return params


def run(inputs, index, out, model="SVM_KNN", params=PARAMS, seeds=2, workers=1):
    splits = make_splits(index, "in_distribution", seed=0, options={"seeds": seeds, "test_fraction": 0.2})
    return evaluate_setting("in_distribution", model, splits=splits, params=params, inputs=inputs, out_dir=out,
                            workers=workers, progress=False)


def test_outputs_and_newton_seconds(data, tmp_path):
    inputs, index = data
    out = tmp_path / "eval"
    summary = run(inputs, index, out)
    assert summary.fitted == ["seed00", "seed01"] and summary.reused == []
    means = pd.read_parquet(out / "splits.parquet")
    assert list(means.columns) == ["setting", "split", "held_out", "model", "metric", "value"]
    assert len(means) == 2 * 5 and set(means["metric"]) == set(metrics.METRICS)
    trials = pd.read_parquet(out / "trials.parquet")
    assert len(trials) == 2 * 8
    assert {"split", "row", "participant", "trial", "modifier", "direction", "pred_modifier",
            "pred_direction", *metrics.METRICS} <= set(trials.columns)
    pred = io.load_npz(out / "predictions.npz")
    assert pred["impulse"].shape == (16, 768) and pred["impulse"].dtype == np.float32
    assert pred["row"].tolist() == trials["row"].tolist()
    # FPAcc is in N·s: recompute from the saved predictions and the true impulse times the participant scale
    true = io.load_npz(inputs.profiles)["impulse"][pred["row"]] * index["scale"].to_numpy()[pred["row"]][:, None]
    np.testing.assert_allclose(trials["FPAcc"], metrics.fpacc(pred["impulse"], true), rtol=1e-5)
    got = means[(means.split == "seed00") & (means.metric == "FDAcc")]["value"].item()
    assert got == pytest.approx(trials[trials.split == "seed00"]["FDAcc"].mean())


def test_checkpoints_reused_and_invalidated(data, tmp_path):
    inputs, index = data
    out = tmp_path / "eval"
    run(inputs, index, out)
    before = {p.name: p.stat().st_mtime_ns for p in (out / "checkpoints").iterdir()}
    again = run(inputs, index, out)
    assert again.fitted == [] and again.reused == ["seed00", "seed01"]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "checkpoints").iterdir()} == before
    changed = run(inputs, index, out, params=with_svm_c(8.0))
    assert changed.fitted == ["seed00", "seed01"]
    # a split leaving the setting takes its checkpoint with it
    fewer = run(inputs, index, out, seeds=1, params=with_svm_c(8.0))
    assert fewer.reused == ["seed00"]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["seed00.json", "seed00.npz"]
    # a changed input file invalidates too
    index2 = index.assign(scale=index["scale"] * 2)
    io.write_parquet(inputs.index, index2)
    assert run(inputs, index2, out, seeds=1, params=with_svm_c(8.0)).fitted == ["seed00"]


def test_code_hash_covers_every_source_file_of_the_package(tmp_path):
    package = tmp_path / "pkg"
    (package / "models" / "__pycache__").mkdir(parents=True)
    (package / "metrics.py").write_text("def fpacc(a, b):\n    return a - b\n")
    (package / "models" / "dmlp.py").write_text("X = 1\n")
    first = code_hash(package)
    (package / "models" / "__pycache__" / "stale.py").write_text("X = 2\n")  # __pycache__ is skipped
    (package / "notes.txt").write_text("not code")
    assert code_hash(package) == first
    (package / "metrics.py").write_text("def fpacc(a, b):\n    return a - b + 1000.0\n")
    edited = code_hash(package)
    (package / "models" / "gru.py").write_text("")
    assert len({first, edited, code_hash(package)}) == 3
    assert code_hash() == code_hash(Path(metrics.__file__).parent)  # the default: the installed forcelang
    split = {"train": [0, 1], "test": [2]}
    keys = {split_key(split=split, model="SVM_KNN", params=PARAMS, hashes={}, seed=0, code=c) for c in (first, edited)}
    assert len(keys) == 2


def test_damaged_checkpoints_are_discarded_with_a_warning_and_refitted(data, tmp_path, capfd):
    inputs, index = data
    out = tmp_path / "eval"
    run(inputs, index, out, seeds=6)
    clean = pd.read_parquet(out / "splits.parquet")
    clean_trials = pd.read_parquet(out / "trials.parquet")
    folder = out / "checkpoints"
    capfd.readouterr()
    truncated = (folder / "seed00.npz").read_bytes()
    (folder / "seed00.npz").write_bytes(truncated[: len(truncated) // 2])
    corrupt = bytearray((folder / "seed01.npz").read_bytes())
    corrupt[len(corrupt) // 2] ^= 0xFF  # same size, one byte flipped
    (folder / "seed01.npz").write_bytes(bytes(corrupt))
    (folder / "seed02.json").write_text('{"key": ')  # unreadable json
    # a valid npz of another split under seed03's json (an interrupted refit of seed03 could leave one)
    (folder / "seed03.npz").write_bytes((folder / "seed05.npz").read_bytes())
    # a consistent npz and json (sha256 included) that lack a test row
    short = {k: v[:-1] for k, v in io.load_npz(folder / "seed04.npz").items()}
    io.save_npz(folder / "seed04.npz", **short)
    meta = io.read_json(folder / "seed04.json")
    io.write_json(folder / "seed04.json", {**meta, "npz_sha256": hashlib.sha256(
        (folder / "seed04.npz").read_bytes()).hexdigest()})
    untouched = (folder / "seed05.json").stat().st_mtime_ns
    again = run(inputs, index, out, seeds=6)
    assert again.fitted == ["seed00", "seed01", "seed02", "seed03", "seed04"] and again.reused == ["seed05"]
    warnings = [line for line in capfd.readouterr().err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 5
    for line, name in zip(warnings, ["seed00.npz", "seed01.npz", "seed02.json", "seed03.npz", "seed04.npz"]):
        assert str(folder / name) in line and f"refitting split {name[:6]}" in line
    assert "holds 7 rows, not the split's 8" in warnings[-1]
    assert (folder / "seed05.json").stat().st_mtime_ns == untouched
    pd.testing.assert_frame_equal(pd.read_parquet(out / "splits.parquet"), clean)
    pd.testing.assert_frame_equal(pd.read_parquet(out / "trials.parquet"), clean_trials)
    assert run(inputs, index, out, seeds=6).reused == [f"seed0{i}" for i in range(6)]


@pytest.mark.parametrize("backend", ["fork", "loky"])
def test_results_do_not_depend_on_workers(data, tmp_path, backend):
    inputs, index = data
    one = run(inputs, index, tmp_path / "one", model="DMLP_B", workers=1)  # in this process
    with_backend = {**PARAMS, "eval": {**PARAMS["eval"], "backend": backend}}
    two = run(inputs, index, tmp_path / "two", model="DMLP_B", params=with_backend, workers=2)
    pd.testing.assert_frame_equal(one.split_means, two.split_means)
    np.testing.assert_array_equal(io.load_npz(tmp_path / "one" / "predictions.npz")["impulse"],
                                  io.load_npz(tmp_path / "two" / "predictions.npz")["impulse"])


def test_sbert_model_needs_and_uses_the_phrase_table(data, tmp_path):
    inputs, index = data
    summary = run(inputs, index, tmp_path / "s", model="DAE_S")
    assert len(summary.split_means) == 10
    with pytest.raises(ValueError, match="phrase table"):
        run(Inputs(profiles=inputs.profiles, index=inputs.index, words=inputs.words), index, tmp_path / "x",
            model="DAE_S")


def test_split_seed_is_the_same_in_another_process_and_distinct():
    code = "from forcelang.evaluate import split_seed; print(split_seed(0, 'in_distribution', 3))"
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={"PYTHONHASHSEED": "123"})  # a hash-based seed would change with the hash seed
    assert int(other.stdout) == split_seed(0, "in_distribution", 3)
    assert len({split_seed(0, s, i) for s in ("a", "b") for i in range(10)}) == 20


def test_protocol_progress_counts_every_stages_splits_and_estimates_the_rest(data, tmp_path):
    """The bar's protocol figures: checkpoints of other stages count as done; their missing splits cost their
    model's mean recorded fit time (or the mean over all models), divided over the workers."""
    inputs, index = data
    params = tiny_params()
    params["paths"] = {**params["paths"], "splits": str(tmp_path / "splits"), "checkpoints": str(tmp_path / "ckpt")}
    params["eval"]["settings"] = ["in_distribution", "ood_direction"]
    params["models"] = {"binary": {"SVM_KNN": "svm_knn", "DMLP_B": "dmlp"}, "sbert": {}}
    splits = {"in_distribution": make_splits(index, "in_distribution", seed=0,
                                             options={"seeds": 4, "test_fraction": 0.2}),
              "ood_direction": make_splits(index, "ood_direction", seed=0, options={"words": "all"})}
    for setting, found in splits.items():
        io.write_json(tmp_path / "splits" / f"{setting}.json", {setting: found})
    assert len(splits["ood_direction"]) == 3
    for setting, model, seconds in [("in_distribution", "DMLP_B", [10.0, 20.0]), ("ood_direction", "SVM_KNN", [1.0])]:
        folder = tmp_path / "ckpt" / setting / model
        folder.mkdir(parents=True)
        for i, s in enumerate(seconds):
            io.write_json(folder / f"s{i}.json", {"fit_seconds": s})

    protocol = ProtocolProgress.scan(params, "in_distribution", "SVM_KNN")
    assert protocol.total == (4 + 3) * 2
    assert protocol.done == 2 + 1  # DMLP_B in_distribution 2, SVM_KNN ood_direction 1; this stage's own not counted
    # missing: DMLP_B in_distribution 2 x 15 s, DMLP_B ood_direction 3 x 15 s, SVM_KNN ood_direction 2 x 1 s
    assert protocol.other_seconds == pytest.approx(2 * 15 + 3 * 15 + 2 * 1)
    assert protocol.postfix(1, 3, 2.0, 1) == f"protocol 4/14 splits, ~{(77 + 6) / 60:.0f} min left"


def test_the_batched_path_writes_the_metrics_of_separate_fits(data, tmp_path, monkeypatch):
    """train.batched: true on the CPU fits a model's splits together (here of different training sizes, one held-out
    direction each) in the stage's process; the outputs match separate fits to float rounding, the checkpoints are
    those fit_and_score writes, and a rerun reuses them."""
    inputs, index = data
    splits = make_splits(index, "ood_direction", seed=0, options={"words": "all"})
    assert len(splits) == 3 and len({len(s["train"]) for s in splits}) > 1  # 26 or 27 rows
    together_calls, fit_together = [], batched.fit_together

    def spy(models, pairs, **kwargs):
        together_calls.append(len(models))
        return fit_together(models, pairs, **kwargs)

    monkeypatch.setattr(batched, "fit_together", spy)
    for model in ("DMLP_B", "DAE_S"):
        runs = {}
        for on in (False, True):
            params = tiny_params()
            params[model]["epochs"] = 6
            params["train"]["batched"] = on
            out = tmp_path / f"{model}-{on}"
            runs[on] = evaluate_setting("ood_direction", model, splits=splits, params=params, inputs=inputs,
                                        out_dir=out, workers=1, progress=False)
            assert runs[on].fitted == [s["name"] for s in splits] and runs[on].device == "cpu"
        separate, together = (tmp_path / f"{model}-{on}" for on in (False, True))
        pd.testing.assert_frame_equal(runs[True].split_means, runs[False].split_means, check_exact=False, atol=1e-5)
        np.testing.assert_allclose(io.load_npz(together / "predictions.npz")["impulse"],
                                   io.load_npz(separate / "predictions.npz")["impulse"], rtol=0, atol=1e-5)
        assert sorted(p.name for p in (together / "checkpoints").iterdir()) == sorted(
            p.name for p in (separate / "checkpoints").iterdir())
        meta = io.read_json(together / "checkpoints" / f"{splits[0]['name']}.json")
        assert meta["device"] == "cpu" and meta["n_train"] == len(splits[0]["train"]) and meta["fit_seconds"] > 0
        again = evaluate_setting("ood_direction", model, splits=splits, params=params, inputs=inputs,
                                 out_dir=together, workers=1, progress=False)
        assert again.fitted == [] and len(again.reused) == 3
    assert together_calls == [3, 3]  # one batched fit of the 3 splits per model, none with batched: false


def test_batched_and_device_are_in_the_checkpoint_key(monkeypatch):
    def key(params, model="DMLP_B"):
        return split_key(split={"train": [0, 1], "test": [2]}, model=model, params=params, hashes={}, seed=0, code="c")

    on = tiny_params()
    on["train"]["batched"] = True
    cpu = key(PARAMS)
    assert key(on) != cpu
    assert key(on, "SVM_KNN") == key(PARAMS, "SVM_KNN")  # SVM_KNN is never batched
    monkeypatch.setattr("torch.cuda.is_available", lambda: True)  # train.device: auto now resolves to cuda
    assert key(PARAMS) != cpu


def test_device_cuda_without_a_gpu_fails_before_any_fit(data, tmp_path, monkeypatch):
    inputs, index = data
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    params = tiny_params()
    params["train"]["device"] = "cuda"
    with pytest.raises(ValueError, match="train.device: cuda, but torch .* sees no CUDA device"):
        run(inputs, index, tmp_path / "cuda", model="DMLP_B", params=params)
    assert not list((tmp_path / "cuda" / "checkpoints").glob("*.json"))

"""Stage ``train_{b,s}@MODEL`` (``stages/train.py``): a loadable model folder from the processed data and params."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import repo_params, synthetic_study
from forcelang import io, vocab
from forcelang.models import load_model
from forcelang.models.training import set_threads
from forcelang.phrases import PhraseTable
from stages import train as train_stage


@pytest.fixture()
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A project folder holding what the train stage reads: profiles, index, phrase table and params.yaml."""
    set_threads(1)
    params = repo_params(epochs=3)
    paths = params["paths"]
    impulse, phrases = synthetic_study(repeats=2)
    io.save_npz(tmp_path / paths["profiles"], impulse=impulse, t=np.linspace(0, 4, 256),
                force=np.zeros((len(impulse), 3, 256), np.float32))
    index = pd.DataFrame({
        "row": np.arange(len(phrases)), "participant": "p00", "procedure": "phrase_to_force",
        "trial": np.arange(len(phrases)), "phrase": [vocab.phrase_text(*p) for p in phrases],
        "modifier": [m for m, _ in phrases], "direction": [d for _, d in phrases], "scale": 1.0,
    })
    io.write_parquet(tmp_path / paths["index"], index)
    vectors = np.random.default_rng(0).normal(size=(len(vocab.MVV_PHRASES), 24))
    PhraseTable(phrases=vocab.MVV_PHRASES, vectors=vectors, model="random-24").save_npz(
        tmp_path / paths["phrase_embeddings"])
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("name", ["DAE_S", "DMLP_B", "SVM_KNN"])
def test_train_writes_a_loadable_model_folder(workdir: Path, name: str) -> None:
    train_stage.main(name)
    folder = workdir / "models" / name
    config = io.read_json(folder / "config.json")
    assert config["name"] == name and config["architecture"] == repo_params()["models"][config["encoding"]][name]
    if name != "SVM_KNN":
        assert config["params"]["epochs"] == 3 and config["n_train"] == 36
        assert (folder / "weights.safetensors").is_file()
        assert (folder / "phrase_table.npz").is_file() == name.endswith("_S")
    model = load_model(folder)
    assert model.phrase_to_force([("slightly", "up")]).shape == (1, 768)
    # a rerun replaces the folder atomically, removes what a save killed halfway left, and leaves nothing else
    (workdir / "models" / f".{name}.killed-save").mkdir()
    (workdir / "models" / f".{name}.killed-save" / "weights.safetensors").write_bytes(b"half")
    train_stage.main(name)
    assert sorted(p.name for p in (workdir / "models").iterdir()) == [name]


def test_train_rejects_an_undeclared_model(workdir: Path) -> None:
    with pytest.raises(ValueError, match="unknown model 'DAE_X'; params.yaml declares SVM_KNN, DMLP_B"):
        train_stage.main("DAE_X")

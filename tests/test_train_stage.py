"""Stage ``train@MODEL`` on real files in a tmp folder: tiny data, tiny epochs, every model saved and reloadable."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from forcelang import io, vocab
from forcelang.models import load_model
from forcelang.models.training import set_threads
from forcelang.phrases import PhraseTable
from conftest import with_packaged_encoder

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_models import synthetic_study  # noqa: E402

from stages import train as train_stage  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    set_threads(1)
    impulse, phrases = synthetic_study(repeats=2)
    io.save_npz(tmp_path / "data/processed/profiles.npz", impulse=impulse, force=np.zeros((len(impulse), 3, 256), np.float32), t=np.linspace(0, 4, 256))
    index = pd.DataFrame(
        {
            "row": np.arange(len(phrases)),
            "participant": "p00",
            "procedure": "phrase_to_force",
            "trial": np.arange(len(phrases)),
            "phrase": [vocab.phrase_text(*p) for p in phrases],
            "modifier": [m for m, _ in phrases],
            "direction": [d for _, d in phrases],
            "scale": 1.0,
        }
    )
    io.write_parquet(tmp_path / "data/processed/index.parquet", index)
    vectors = np.random.default_rng(0).normal(size=(len(vocab.MVV_PHRASES), 24))
    PhraseTable(phrases=vocab.MVV_PHRASES, vectors=vectors, model="random-24").save_npz(
        tmp_path / "data/processed/phrase_embeddings.npz"
    )
    params = with_packaged_encoder(yaml.safe_load((REPO / "params.yaml").read_text()))
    for name in ("DMLP_B", "DMLP_S", "DAE_B", "DAE_S"):
        params[name]["epochs"] = 3
    params["tracking"]["enabled"] = False
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("name", ["DAE_S", "DMLP_B", "SVM_KNN"])
def test_train_writes_a_loadable_model_folder(workdir: Path, name: str) -> None:
    train_stage.main(name)
    folder = workdir / "models" / name
    config = io.read_json(folder / "config.json")
    assert config["name"] == name
    if name != "SVM_KNN":
        assert config["params"]["epochs"] == 3 and config["n_train"] == 36
        assert (folder / "weights.safetensors").is_file()
        assert (folder / "phrase_table.npz").is_file() == name.endswith("_S")
    model = load_model(folder)
    assert model.phrase_to_force([("slightly", "up")]).shape == (1, 768)
    # a rerun replaces the folder atomically and leaves no temporary folder behind
    train_stage.main(name)
    assert sorted(p.name for p in (workdir / "models").iterdir()) == [name]


def test_train_rejects_an_unknown_model(workdir: Path) -> None:
    with pytest.raises(ValueError, match="unknown model 'DAE_X'"):
        train_stage.main("DAE_X")

"""``forcelang.models``: the models params.yaml declares, built from their sections, loaded from their folders."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import repo_params, synthetic_study
from forcelang.models import declared, load_model, make_model, phrase_vectors, save_model, spec
from forcelang.models.dae import DAE
from forcelang.phrases import BinaryVector


def test_the_shipped_declaration_is_the_papers_five_in_the_papers_order() -> None:
    models = declared(repo_params())
    assert list(models) == ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_S"]
    assert [(m.architecture, m.encoding) for m in models.values()] == [
        ("svm_knn", "binary"), ("dmlp", "binary"), ("dmlp", "sbert"), ("dae", "binary"), ("dae", "sbert")]


def test_a_sixth_model_needs_only_a_declaration_and_a_params_section(tmp_path) -> None:
    params = repo_params(epochs=2)
    params["models"]["binary"]["DAE_B_WIDE"] = "dae"
    params["DAE_B_WIDE"] = {**params["DAE_B"], "hidden": [64, 32], "latent_dim": 4}
    assert list(declared(params)) == ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_B_WIDE", "DAE_S"]
    impulse, phrases = synthetic_study(repeats=1)
    model = make_model(params, "DAE_B_WIDE", phrase_vectors=phrase_vectors(params, "DAE_B_WIDE", phrases, "unused"))
    assert isinstance(model, DAE) and model.name == "DAE_B_WIDE"
    model.fit(impulse, phrases)
    assert model.nets_.force_encoder[-1].out_features == 4
    loaded = load_model(save_model(model, tmp_path / "DAE_B_WIDE"))
    assert loaded.name == "DAE_B_WIDE" and np.array_equal(loaded.phrase_to_force(phrases), model.phrase_to_force(phrases))


def test_a_missing_or_unknown_hyperparameter_is_named() -> None:
    params = repo_params()
    vectors = BinaryVector.for_data("data_words", [("", "up")])
    del params["DAE_B"]["latent_dim"]
    params["DAE_B"]["widht"] = 3
    with pytest.raises(ValueError, match=r"DAE_B \(architecture dae\): unknown keys \['widht'\]; "
                                         r"missing keys \['latent_dim'\]"):
        make_model(params, "DAE_B", phrase_vectors=vectors)


def test_declaration_errors_are_named() -> None:
    params = repo_params()
    with pytest.raises(ValueError, match="unknown model 'DAE_X'"):
        spec(params, "DAE_X")
    params["models"]["sbert"]["GPT_S"] = "gpt"
    params["GPT_S"] = {}
    with pytest.raises(ValueError, match="architecture 'gpt': expected forcelang/models/gpt.py defining MODEL"):
        make_model(params, "GPT_S", phrase_vectors=BinaryVector.for_data("mvv62", []))
    params["models"]["sbert"]["NOPE_S"] = "dae"
    with pytest.raises(ValueError, match=r"models \['NOPE_S'\] are declared under 'models' but have no params"):
        declared(params)
    with pytest.raises(ValueError, match="binary and sbert"):
        declared({"models": {"onehot": {}}})


def test_phrase_vectors_must_match_the_declared_encoding() -> None:
    with pytest.raises(ValueError, match="DAE_S is declared under models.sbert but was given BinaryVector"):
        make_model(repo_params(), "DAE_S", phrase_vectors=BinaryVector.for_data("mvv62", []))

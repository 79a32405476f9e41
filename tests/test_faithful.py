"""docs/method.md §9: ``params.yaml`` as shipped behaves like the authors' released code, item by item, on hand-computed cases.

The preprocessing (strict trim, no scaling) is checked in ``test_preprocess.py``, the nearest-trial k-NN and the
``i / 255`` ramp in ``models/test_svm_knn.py``; this file holds the params contract, the phrase vector, the phrase loss and
the networks.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml

from conftest import repo_params
from forcelang import faithful, io, vocab
from forcelang.models import make_model
from forcelang.models.phrase_codecs import BinaryCodec
from forcelang.phrases import BinaryVector

REPO = Path(__file__).resolve().parents[1]
SHIPPED = io.load_params(REPO / "params.yaml")


def test_shipped_params_select_the_authors_behaviour_everywhere():
    assert faithful.deviations(SHIPPED) == {}
    changed = {**SHIPPED, "DAE_B": {**SHIPPED["DAE_B"], "dropout_nets": "encoders"}}
    assert faithful.deviations(changed) == {"DAE_B.dropout_nets": ("encoders", "all")}
    p = SHIPPED
    assert p["data"]["procedures"] == ["phrase_to_force"]
    assert p["preprocess"] == {"normalize": "none", "trim": "strict", "duration": 4.0, "steps": 256}
    assert p["embed"]["sbert_model"] == p["metrics"]["sbert_model"] == "all-mpnet-base-v2"
    assert p["embed"]["direction_join"] == p["metrics"]["direction_join"] == "space"
    assert p["binary"] == {"vector": "data_words"}
    assert {k: p["SVM_KNN"][k] for k in ("C", "knn", "k", "ramp")} == {
        "C": 32.0, "knn": "nearest_trials", "k": 1, "ramp": "linspace"}
    for name in ("DMLP_B", "DMLP_S"):
        assert p[name]["activation_force_to_phrase"] == "silu"
        assert (p[name]["dropout_force_to_phrase"], p[name]["dropout_phrase_to_force"]) == (0.0, 0.1)
    for name in ("DAE_B", "DAE_S"):
        assert (p[name]["dropout"], p[name]["dropout_nets"], p[name]["contrastive"]) == (0.1, "all", "infonce")
        assert (p[name]["k_r"], p[name]["k_z"], p[name]["k_t"], p[name]["temperature"]) == (1.0, 1.0, 1.0, 0.1)
    for name in ("DMLP_B", "DAE_B"):
        assert p[name]["ce_scale"] == "vector_mean"
    for name in ("DMLP_B", "DMLP_S", "DAE_B", "DAE_S"):
        assert (p[name]["epochs"], p[name]["lr"], p[name]["noise"], p[name]["hidden"]) == (1024, 0.001, 0.05, [512, 128])
    assert p["train"]["precision"] == "fp32"


def test_every_stage_depends_on_the_faithful_params_it_reads():
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    assert "preprocess.trim" in stages["resample"]["params"]
    assert "embed.direction_join" in stages["embed"]["params"]
    assert "metrics.direction_join" in stages["embed_words"]["params"]
    assert "binary" in stages["evaluate_b"]["params"] and "binary" in stages["train_b"]["params"]
    assert "binary" not in stages["evaluate_s"]["params"] and "binary" not in stages["train_s"]["params"]


def test_shipped_models_are_built_as_the_authors_code():
    phrases = [("slightly", "up"), ("", "down-forward")]
    binary = BinaryVector.for_data(SHIPPED["binary"]["vector"], phrases)
    svm = make_model(SHIPPED, "SVM_KNN", phrase_vectors=binary)
    assert (svm.params["knn"], svm.params["ramp"], svm.phrase_vectors) == ("nearest_trials", "linspace", binary)
    nets = make_model(SHIPPED, "DMLP_B", phrase_vectors=binary)._nets(768)
    assert isinstance(nets.force_to_phrase[1], torch.nn.SiLU) and isinstance(nets.phrase_to_force[1], torch.nn.ReLU)
    dae = make_model(SHIPPED, "DAE_B", phrase_vectors=binary)._nets(768)
    assert all(isinstance(net[1], torch.nn.ReLU) for net in dae.children())


# ---- the binary phrase vector (src/embedder.py BinaryEmbedder on merge_directions, as results.ipynb runs it)
def test_data_words_vector_is_two_slots_over_the_sorted_word_list():
    phrases = [("slightly", "up"), ("", "down-forward"), ("greatly", "left")]
    vector = BinaryVector.for_data("data_words", phrases)
    # np.unique of both columns, "" included, the direction words joined by a space
    assert vector.words == ("", "down forward", "greatly", "left", "slightly", "up")
    assert vector.dim == 12
    codes = vector.codes(phrases + [("lightly", "up")])
    np.testing.assert_array_equal(codes, [[4, 5], [0, 1], [2, 3], [-1, 5]])  # -1: a word the data never used
    one_hot = vector.encode(phrases[1:2] + [("lightly", "up")])
    np.testing.assert_array_equal(one_hot, [[1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0],
                                            [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1]])
    # decoding: the argmax over every word of the slot, spelled back as the project's labels
    assert vector.decode(vector.encode(phrases)) == phrases
    scores = np.zeros((1, 12))
    scores[0, 1] = scores[0, 6 + 4] = 1.0  # slot 1 -> "down forward", slot 2 -> "slightly": not masked
    assert vector.decode(scores) == [("down-forward", "slightly")]


def test_mvv62_is_the_fixed_spec_vector():
    vector = BinaryVector.for_data("mvv62", [])
    assert vector.dim == 62 and vector.words == vocab.MODIFIER_SLOT
    with pytest.raises(ValueError, match="binary.vector must be one of data_words, mvv62"):
        BinaryVector.for_data("three_slots", [])


# ---- the phrase loss (src/model.py phrase_cross_entropy)
def test_phrase_cross_entropy_of_a_known_two_trial_batch():
    ln3 = math.log(3.0)
    # 2 trials x 2 slots x 2 words. Softmax probabilities of the targets: .75, .5 | .25, .75
    logits = torch.tensor([[ln3, 0.0, 0.0, 0.0], [0.0, ln3, ln3, 0.0]])
    targets = torch.tensor([[0, 1], [0, 0]])
    expected = -(math.log(0.75 + 1e-9) + math.log(0.5 + 1e-9) + math.log(0.25 + 1e-9) + math.log(0.75 + 1e-9)) / 8
    two_words = BinaryVector("data_words", ("", "up"))
    vector_mean, slot_sum = BinaryCodec(two_words, "vector_mean"), BinaryCodec(two_words, "slot_sum")
    assert vector_mean.error(logits, targets).item() == pytest.approx(expected, rel=1e-6)
    # the same as the authors' dense form: -mean(Y * log(softmax + 1e-9)) over all n x 2W entries
    y = torch.tensor([[1.0, 0, 0, 1], [1, 0, 1, 0]])
    dense = -torch.mean(y * torch.log(F.softmax(logits.reshape(2, 2, 2), -1).reshape(2, 4) + 1e-9))
    assert vector_mean.error(logits, targets).item() == pytest.approx(dense.item(), rel=1e-6)
    # slot_sum, the variant: each slot's cross-entropy averaged over the trials, summed (= 8 / 2 = 4 x larger here)
    by_hand = -(math.log(0.75) + math.log(0.25)) / 2 - (math.log(0.5) + math.log(0.75)) / 2
    assert slot_sum.error(logits, targets).item() == pytest.approx(by_hand, rel=1e-6)


# ---- the networks (src/model.py MLPModel, DualAutoencoderModel): layer order in tests/models/test_dmlp.py
def tiny_study() -> tuple[np.ndarray, list[tuple[str, str]]]:
    rng = np.random.default_rng(0)
    phrases = [("slightly", "up"), ("greatly", "left"), ("", "down-forward")] * 4
    finals = np.stack([vocab.direction_vector(d) for _, d in phrases]) * rng.uniform(1, 3, (12, 1))
    return (finals[:, :, None] * np.linspace(0, 1, 256)).reshape(12, 768).astype(np.float32), phrases


def fit_tiny(name: str, **overrides) -> np.ndarray:
    """phrase -> force of model ``name`` (shipped params, small nets, 5 epochs) fitted on :func:`tiny_study`."""
    impulse, phrases = tiny_study()
    params = repo_params(epochs=5)
    params[name].update({"hidden": [16, 8], "seed": 3, **({"latent_dim": 4} if name == "DAE_B" else {}), **overrides})
    model = make_model(params, name, phrase_vectors=BinaryVector.for_data("data_words", phrases))
    return model.fit(impulse, phrases).phrase_to_force(phrases)


def test_dae_dropout_acts_on_the_decoders_too():
    fits = {nets: fit_tiny("DAE_B", dropout_nets=nets) for nets in ("all", "encoders")}
    assert not np.allclose(fits["all"], fits["encoders"])
    no_dropout = {nets: fit_tiny("DAE_B", dropout=0.0, dropout_nets=nets) for nets in ("all", "encoders")}
    np.testing.assert_array_equal(no_dropout["all"], no_dropout["encoders"])


def test_dmlp_dropout_is_on_the_phrase_to_force_net():
    def fit(**overrides):
        return fit_tiny("DMLP_B", **overrides)

    assert not np.allclose(fit(), fit(dropout_phrase_to_force=0.0))
    np.testing.assert_array_equal(fit(dropout_phrase_to_force=0.0), fit(dropout_phrase_to_force=0.0))


def test_improvements_file_turns_on_the_projects_variants():
    variants = yaml.safe_load((REPO / "params" / "improvements.yaml").read_text())
    merged = {section: {**SHIPPED.get(section, {}), **values} for section, values in variants.items()}
    departures = faithful.deviations({**SHIPPED, **merged})
    assert departures and all(key in faithful.AUTHORS_CODE for key in departures)
    assert "preprocess.normalize" not in departures  # the scaling that flipped the paper's ordering stays off

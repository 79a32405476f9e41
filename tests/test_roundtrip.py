"""The round-trip table (phrase -> force by one model, back to a phrase by another) and its report section."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import repo_params
from forcelang import io, vocab
from forcelang.models import make_model
from forcelang.phrases import BinaryVector
from forcelang.report import configuration, readme
from forcelang.roundtrip import COLUMNS, cycle_table, markdown

REPO = Path(__file__).resolve().parents[1]
DIRECTIONS = ["left", "right", "up", "down", "forward", "backward"]


def study(n: int = 72, seed: int = 0):
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0.0, 1.0, 256)
    impulse, phrases = [], []
    for i in range(n):
        direction, modifier = DIRECTIONS[i % 6], ("slightly", "greatly")[(i // 6) % 2]
        final = vocab.direction_vector(direction) * (0.5 if modifier == "slightly" else 2.0) * rng.uniform(0.9, 1.1)
        impulse.append((final[:, None] * ramp).reshape(-1))
        phrases.append((modifier, direction))
    return np.asarray(impulse, dtype=np.float32), phrases


def test_cycle_table_counts_the_phrases_that_come_back():
    impulse, phrases = study()
    params, vectors = repo_params(epochs=2), BinaryVector.for_data("data_words", phrases)
    params["DMLP_B"]["hidden"] = [8]
    models = {name: make_model(params, name, phrase_vectors=vectors).fit(impulse, phrases)
              for name in ("SVM_KNN", "DMLP_B")}
    distinct = sorted(set(phrases))
    table = cycle_table(models, distinct)
    assert list(table.columns) == COLUMNS and len(table) == 4
    assert set(zip(table.translator, table.describer)) == {(a, b) for a in models for b in models}
    svm = table[(table.translator == "SVM_KNN") & (table.describer == "SVM_KNN")].iloc[0]
    # the nearest training trial's J(T), read back by the SVCs trained on those J(T): every phrase comes back
    assert (svm.phrases, svm.modifier_back, svm.direction_back, svm.phrase_back) == (12, 1.0, 1.0, 1.0)
    assert ((table.phrase_back <= table.modifier_back) & (table.phrase_back <= table.direction_back)).all()
    text = markdown(table)
    assert "| SVM_KNN | **1.00** |" in text and text.count("**") == 4


def test_the_translators_get_what_translate_method_reads_in_each_phrase_text():
    from forcelang.mapping import phrase_reader

    impulse, phrases = study()
    params, vectors = repo_params(epochs=2), BinaryVector.for_data("data_words", phrases)
    models = {"SVM_KNN": make_model(params, "SVM_KNN", phrase_vectors=vectors).fit(impulse, phrases)}
    distinct = sorted(set(phrases))
    assert params["translate"]["method"] == "compose"
    read = phrase_reader(params)
    assert read(["Move slightly down and forward.", "Move left."]) == [("slightly", "down-forward"), ("", "left")]
    pd.testing.assert_frame_equal(cycle_table(models, distinct, read=read), cycle_table(models, distinct))
    texts = []
    always_left = cycle_table(models, distinct, read=lambda t: texts.extend(t) or [("slightly", "left")] * len(t))
    assert texts == [vocab.phrase_text(*p, "and") for p in distinct]
    assert always_left.direction_back.iloc[0] == 1 / 6  # only the left phrases come back
    with pytest.raises(ValueError, match="text mapping \\(compose\\) refuses 'left and right'"):
        read(["Move left.", "left and right"])


def test_report_states_the_configuration_and_the_round_trip():
    params = io.load_params(REPO / "params.yaml")
    encoders = {"phrase": "mpnet (test)", "metric": "mpnet (test)"}
    assert "this is the paper's configuration" in "\n".join(configuration(params, encoders))
    assert "(`translate.method`): compose (no figure" in "\n".join(configuration(params, encoders))
    params["SVM_KNN"]["knn"] = "phrase_mean"
    lines = "\n".join(configuration(params, encoders))
    assert "`SVM_KNN.knn: phrase_mean` (code: nearest_trials)" in lines and "mpnet (test)" in lines
    cycles = pd.DataFrame([("A", "A", 235, 1.0, 0.5, 0.5)], columns=COLUMNS)
    text = readme({}, pd.DataFrame(), {}, {}, config=configuration(params, encoders), cycles=cycles)
    assert "## Configuration" in text and "## Round trip" in text and "| A | **0.50** |" in text

"""Metrics of docs/method.md §6 on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from forcelang import metrics
from forcelang.metrics import WordTable
from forcelang.phrases import metric_words


def profile(final: tuple[float, float, float]) -> np.ndarray:
    """A (1, 768) impulse ramping linearly to ``final`` on each axis."""
    ramp = np.arange(1, 257) / 256
    return np.concatenate([f * ramp for f in final])[None, :]


@pytest.fixture
def table() -> WordTable:
    words = metric_words()
    rng = np.random.default_rng(0)
    return WordTable(words=words, vectors=rng.normal(size=(len(words), 8)), model="random")


def test_fpacc_is_mse_over_all_values():
    true = np.zeros((2, 768))
    pred = np.zeros((2, 768))
    pred[0, :] = 2.0
    pred[1, :384] = 1.0
    np.testing.assert_allclose(metrics.fpacc(pred, true), [4.0, 0.5])


def test_fdacc_hand_cases():
    true = np.vstack([profile((1, 0, 0)), profile((1, 0, 0)), profile((0, 3, 4)), profile((1, 1, 0)), profile((0, 0, 0))])
    pred = np.vstack([profile((2, 0, 0)), profile((-5, 0, 0)), profile((0, 0, 1)), profile((0, 0, 0)), profile((1, 0, 0))])
    np.testing.assert_allclose(metrics.fdacc(pred, true), [1.0, -1.0, 0.8, 0.0, 0.0])


def test_fdacc_uses_only_the_final_step():
    true = profile((1, 0, 0))
    pred = true.copy()
    pred[0, 100] = -50.0  # middle of Jx: no effect on J(T)
    assert metrics.fdacc(pred, true)[0] == pytest.approx(1.0)


def test_zero_tolerance_is_documented_and_small():
    tiny = profile((metrics.ZERO_IMPULSE_TOL / 10, 0, 0))
    assert metrics.fdacc(tiny, profile((1, 0, 0)))[0] == 0.0


def test_identical_words_score_exactly_one(table):
    words = ["", "slightly", "greatly"]
    assert metrics.modsim(words, words, table).tolist() == [1.0, 1.0, 1.0]
    dirs = ["", "left-up", "down-forward"]
    assert metrics.dirsim(dirs, dirs, table).tolist() == [1.0, 1.0, 1.0]


def test_word_similarity_is_the_cosine_of_table_vectors():
    table = WordTable(words=["", "slightly", "greatly"], vectors=[[1.0, 0.0], [1.0, 1.0], [0.0, -2.0]], model="hand")
    np.testing.assert_allclose(metrics.modsim(["slightly", "", "greatly"], ["", "greatly", "slightly"], table),
                               [np.sqrt(0.5), 0.0, -np.sqrt(0.5)])


def test_empty_and_unknown_words(table):
    assert metrics.modsim([""], [""], table)[0] == 1.0
    assert metrics.modsim(["slightly"], [""], table)[0] < 1.0
    with pytest.raises(KeyError, match="'hugely' is not in the metric word table"):
        table.vector("hugely")
    with pytest.raises(KeyError, match="not in the metric word table"):
        metrics.dirsim(["left-right"], ["left"], table)


def test_dirsim_looks_up_direction_text_joined_as_the_table_says():
    # docs/method.md §9: the authors' DirSim encodes the direction words joined by a space ("left up")
    assert "left up" in metric_words() and "left and up" in metric_words("and")
    vectors = [[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]
    spaced = WordTable(words=["", "left up", "left"], vectors=vectors, model="h")
    assert spaced.join == "space"
    assert metrics.dirsim(["left-up"], ["left"], spaced)[0] == pytest.approx(np.sqrt(0.5))
    anded = WordTable(words=["", "left and up", "left"], vectors=vectors, model="h", join="and")
    assert metrics.dirsim(["left-up"], ["left"], anded)[0] == pytest.approx(np.sqrt(0.5))
    with pytest.raises(KeyError, match="left up"):
        metrics.dirsim(["left-up"], ["left"], WordTable(words=["", "left and up", "left"], vectors=vectors, model="h"))


def test_score_frame(table):
    true = np.vstack([profile((1, 0, 0)), profile((0, 1, 0))])
    pred = np.vstack([profile((1, 0, 0)), profile((0, -1, 0))])
    df = metrics.score(pred_impulse=pred, true_impulse=true, pred_phrases=[("slightly", "left"), ("", "up")],
                       true_phrases=[("slightly", "left"), ("greatly", "up")], table=table)
    assert list(df.columns) == list(metrics.METRICS)
    assert df.loc[0].tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    assert df.loc[1, "FDAcc"] == pytest.approx(-1.0)
    assert df.loc[1, "PhraseSim"] == pytest.approx((df.loc[1, "ModSim"] + 1.0) / 2)


def test_word_table_npz_roundtrip(tmp_path, table):
    from forcelang import io

    io.save_npz(tmp_path / "w.npz", word=np.array(table.words), vector=np.stack([table.vector(w) for w in table.words]),
                model=np.array(table.model))
    back = WordTable.from_npz(tmp_path / "w.npz")
    assert back.words == table.words
    np.testing.assert_allclose(back.vector("smoothly"), table.vector("smoothly"), atol=1e-6)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(n, 3 \* steps\)"):
        metrics.fpacc(np.zeros((1, 10)), np.zeros((1, 10)))
    # any number of steps: 128 steps per axis score as well as 256
    assert metrics.fpacc(np.ones((2, 384)), np.zeros((2, 384))).tolist() == [1.0, 1.0]

"""Splits of docs/method.md §7 + loso: stable for a seed, OOD/loso sides disjoint, clear errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from forcelang.splits import make_splits

ALL = ["in_distribution", "ood_modifier", "ood_direction", "loso"]


@pytest.fixture
def index() -> pd.DataFrame:
    rng = np.random.default_rng(1)
    n = 60
    return pd.DataFrame({
        "row": np.arange(n),
        "participant": [f"p{i % 3:02d}" for i in range(n)],
        "modifier": rng.choice(["", "slightly", "greatly", "quickly"], size=n),
        "direction": rng.choice(["left", "forward-left", "up", "left-up"], size=n),
    })


def splits(index, *, settings=ALL, seed=0, **over) -> dict[str, list[dict]]:
    """``{setting: make_splits(...)}`` for ``settings``, each with its ``eval.<setting>`` options (``over`` replaces
    one setting's)."""
    options = dict(in_distribution={"seeds": 3, "test_fraction": 0.1}, ood_modifier={"words": "all"},
                   ood_direction={"words": "all"}, loso={"participants": "all"})
    options.update(over)
    return {s: make_splits(index, s, seed=seed, options=options[s]) for s in settings}


def test_stable_for_a_seed_and_seed_matters(index):
    assert splits(index) == splits(index)
    assert splits(index)["in_distribution"] != splits(index, seed=1)["in_distribution"]
    # adding seeds keeps the earlier ones
    more = splits(index, in_distribution={"seeds": 5, "test_fraction": 0.1})["in_distribution"]
    assert more[:3] == splits(index)["in_distribution"]


def test_in_distribution_fraction_and_cover(index):
    for s in splits(index)["in_distribution"]:
        assert len(s["test"]) == 6 and s["held_out"] is None
        assert sorted(s["train"] + s["test"]) == list(range(60))
        assert s["test"] == sorted(s["test"])


def test_ood_sides_hold_exactly_the_word(index):
    out = splits(index)
    assert [s["name"] for s in out["ood_modifier"]] == ["slightly", "greatly", "quickly"]  # never ""
    for setting, column in (("ood_modifier", "modifier"), ("ood_direction", "direction")):
        for s in out[setting]:
            with_word = sorted(index.loc[index[column] == s["held_out"], "row"])
            assert s["test"] == with_word
            assert not set(index.loc[s["train"], column]) & {s["held_out"]}
    left = next(s for s in out["ood_direction"] if s["name"] == "left")
    assert set(index.loc[left["train"], "direction"]) >= {"forward-left", "left-up"}


def test_loso_never_puts_a_participant_on_both_sides(index):
    out = splits(index)["loso"]
    assert [s["name"] for s in out] == ["p00", "p01", "p02"]
    for s in out:
        test_people = set(index.loc[s["test"], "participant"])
        assert test_people == {s["held_out"]}
        assert not test_people & set(index.loc[s["train"], "participant"])


def test_listed_words_and_errors(index):
    out = splits(index, ood_modifier={"words": ["greatly"]}, ood_direction={"words": ["up", "left"]})
    assert [s["name"] for s in out["ood_direction"]] == ["up", "left"]
    with pytest.raises(ValueError, match="unknown \\['hugely'\\]"):
        splits(index, ood_modifier={"words": ["hugely"]})
    with pytest.raises(ValueError, match="occur in no trial"):
        splits(index, ood_modifier={"words": ["softly"]})
    with pytest.raises(ValueError, match="empty train side"):
        make_splits(index.assign(participant="p00"), "loso", seed=0, options={"participants": "all"})
    with pytest.raises(ValueError, match="unknown 'loocv'"):
        make_splits(index, "loocv", seed=0, options={})

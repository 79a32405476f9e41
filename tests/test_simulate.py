"""The built-in simulated study (forcelang.simulate): determinism, the docs/method.md §2 layout, counts and plausibility."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from forcelang import vocab
from forcelang.cli import app
from forcelang.rawdata import validate_participant
from forcelang.simulate import BASIC_DIRECTIONS, DIRECTION_SYNONYMS, TRIALS_PER_PROCEDURE, simulate_study

TRIAL_COLUMNS = ["procedure", "trial", "phrase", "modifier", "direction"]
FORCE_COLUMNS = ["procedure", "trial", "t", "fx", "fy", "fz"]
STRONG, WEAK = ("greatly", "harshly", "significantly"), ("slightly", "softly", "lightly")
FAST, SLOW = ("quickly", "immediately"), ("slowly", "gradually")


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, pd.DataFrame, pd.DataFrame]:
    """Ten simulated participants: every trial (with its duration and peak |F|) and every sample."""
    root = tmp_path_factory.mktemp("raw")
    simulate_study(root, participants=10, seed=0)
    trials, forces = [], []
    for folder in sorted(root.iterdir()):
        trials.append(pd.read_csv(folder / "trials.csv", keep_default_na=False).assign(participant=folder.name))
        forces.append(pd.read_csv(folder / "forces.csv").assign(participant=folder.name))
    samples = pd.concat(forces, ignore_index=True)
    samples["norm"] = np.sqrt(samples["fx"] ** 2 + samples["fy"] ** 2 + samples["fz"] ** 2)
    per_trial = samples.groupby(["participant", "procedure", "trial"]).agg(
        duration=("t", "max"), peak=("norm", "max"), samples=("t", "size")
    )
    table = pd.concat(trials, ignore_index=True).join(per_trial, on=["participant", "procedure", "trial"])
    return root, table, samples


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path):
    first = simulate_study(tmp_path / "a", participants=2, seed=3)
    simulate_study(tmp_path / "b", participants=2, seed=3)
    assert [p.name for p in first] == ["p00", "p01"]
    assert tree_bytes(tmp_path / "a") == tree_bytes(tmp_path / "b")
    simulate_study(tmp_path / "c", participants=3, seed=3)
    more = tree_bytes(tmp_path / "c")
    assert {k: v for k, v in more.items() if not k.startswith("p02")} == tree_bytes(tmp_path / "a")
    simulate_study(tmp_path / "d", participants=2, seed=4)
    assert tree_bytes(tmp_path / "d") != tree_bytes(tmp_path / "a")


def test_cli_writes_the_same_study(tmp_path):
    result = CliRunner().invoke(app, ["simulate", str(tmp_path / "cli"), "--participants", "2", "--seed", "5"])
    assert result.exit_code == 0, result.output
    simulate_study(tmp_path / "api", participants=2, seed=5)
    assert tree_bytes(tmp_path / "cli") == tree_bytes(tmp_path / "api")


def test_layout_matches_spec(study):
    root, table, _ = study
    assert sorted(p.name for p in root.iterdir()) == [f"p{i:02d}" for i in range(10)]
    for folder in root.iterdir():
        trials = pd.read_csv(folder / "trials.csv", keep_default_na=False)
        forces = pd.read_csv(folder / "forces.csv")
        assert list(trials.columns) == TRIAL_COLUMNS and list(forces.columns) == FORCE_COLUMNS
        assert not trials.duplicated(["procedure", "trial"]).any()
        keys = set(zip(trials["procedure"], trials["trial"]))
        assert set(zip(forces["procedure"], forces["trial"])) == keys  # every trial has samples, and only trials
        assert np.isfinite(forces[["t", "fx", "fy", "fz"]].to_numpy()).all()
        for _, trial in forces.groupby(["procedure", "trial"]):
            t = trial["t"].to_numpy()
            assert t[0] == 0.0 and (np.diff(t) > 0).all()
    assert set(table["modifier"]) <= {""} | set(vocab.MODIFIERS)
    assert set(table["direction"]) <= set(vocab.DIRECTIONS)
    assert set(table["procedure"]) == set(vocab.PROCEDURES)


def test_output_passes_raw_validation(study):
    root, _, _ = study
    for folder in sorted(root.iterdir()):
        assert validate_participant(folder) == []


def test_phrase_to_force_prompts(study):
    _, table, _ = study
    prompts = table[table["procedure"] == "phrase_to_force"]
    for _, one in prompts.groupby("participant"):
        assert list(one["trial"]) == list(range(TRIALS_PER_PROCEDURE))
        basic = one[one["trial"] < 6]
        assert sorted(basic["direction"]) == sorted(BASIC_DIRECTIONS) and (basic["modifier"] == "").all()
    later = prompts[prompts["trial"] >= 6]
    assert (later["modifier"] != "").mean() > 0.6
    assert later["direction"].str.contains("-").mean() > 0.6
    assert set(later["modifier"]) == {""} | set(vocab.MODIFIERS)
    for phrase, modifier, direction in zip(prompts["phrase"], prompts["modifier"], prompts["direction"]):
        assert (modifier in phrase.split()) if modifier else True
        assert all(any(s in phrase for s in DIRECTION_SYNONYMS[w]) for w in vocab.direction_words(direction))
    # varied word order: both "modifier first" and "modifier last", both orders of a compound
    assert later["phrase"].str.split().str[0].isin(vocab.MODIFIERS).any()
    assert later["phrase"].str.split().str[-1].isin(vocab.MODIFIERS).any()


def test_force_to_phrase_is_robot_ramps_with_chosen_words(study):
    _, table, _ = study
    robot = table[table["procedure"] == "force_to_phrase"]
    assert robot.groupby("participant").size().eq(TRIALS_PER_PROCEDURE).all()
    assert robot["peak"].between(0.3, 20.0).all()  # 0.5-15 N commanded, plus tremor, bias and noise
    assert robot["duration"].between(1.0, 4.6).all()  # 1-4 s motions with a short rest on either side
    assert robot["modifier"].nunique() >= 8


def test_modifiers_change_magnitude_and_duration_as_the_words_mean(study):
    _, table, _ = study
    human = table[(table["procedure"] == "phrase_to_force")]
    peak = human.groupby("modifier")["peak"].mean()
    duration = human.groupby("modifier")["duration"].mean()
    assert peak[list(STRONG)].min() > peak[list(WEAK)].max()
    assert peak[""] > peak[list(WEAK)].max() and peak[""] < peak[list(STRONG)].min()
    assert duration[list(FAST)].max() < duration[list(SLOW)].min()
    assert duration[list(FAST)].max() < duration[""] < duration[list(SLOW)].min()
    assert human["duration"].between(1.0, 4.0).mean() > 0.6
    assert (human["duration"] > 4.0).sum() >= 5  # some long ones to trim


def test_sampling_clock_is_irregular_and_participants_differ(study):
    _, table, samples = study
    dt = samples.groupby(["participant", "procedure", "trial"])["t"].diff().dropna()
    assert 60.0 < 1.0 / dt.median() < 130.0
    assert dt.std() / dt.mean() > 0.1
    assert dt.max() > 2.5 * dt.median()  # dropped samples leave gaps
    plain = table[(table["procedure"] == "phrase_to_force") & (table["modifier"] == "")]
    strength = plain.groupby("participant")["peak"].median()
    assert strength.max() > 1.5 * strength.min()


def test_forces_point_where_the_words_say(study):
    _, table, samples = study
    mean = samples.groupby(["participant", "procedure", "trial"])[["fx", "fy", "fz"]].mean()
    mean = mean.loc[list(zip(table["participant"], table["procedure"], table["trial"]))].to_numpy()
    named = np.stack([vocab.direction_vector(d) for d in table["direction"]])
    cosine = np.sum(mean * named, axis=1) / np.linalg.norm(mean, axis=1)
    agree = pd.Series(cosine > 0.8).groupby(table["procedure"].to_numpy()).mean()
    assert agree["phrase_to_force"] > 0.95  # the participant pushes as told
    assert 0.6 < agree["force_to_phrase"] < 0.97  # the participant sometimes names a neighbouring direction

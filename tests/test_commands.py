"""The ``compose`` reading of everyday commands (``forcelang/commands.py``), on hand-checked cases: every axis and
its synonyms, compounds, the modifier groups, misspellings, what is refused and what is not a command."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from forcelang import vocab
from forcelang.commands import CommandRefused, edit_distance, parse, spelled, tokens
from forcelang.lexicon import GROUP_OF, MODIFIER_GROUPS
from conftest import REPO


def read(text: str) -> tuple[str, str]:
    reading = parse(text)
    assert reading.refusal is None, f"{text!r} refused: {reading.refusal}"
    return reading.phrase


@pytest.mark.parametrize("text, direction", [
    ("move it to the right", "right"), ("go rightwards", "right"), ("right", "right"),
    ("push it left", "left"), ("slide it leftward", "left"), ("to the left please", "left"),
    ("move forward", "forward"), ("go ahead", "forward"), ("push it away from me", "forward"),
    ("move it onwards", "forward"),
    ("move back", "backward"), ("go backwards", "backward"), ("bring it toward me", "backward"),
    ("bring it towards you", "backward"), ("pull it", "backward"), ("back up", "backward"),
    ("raise it", "up"), ("lift it", "up"), ("go upward", "up"), ("a bit higher", "up"),
    ("lower it", "down"), ("drop it", "down"), ("move it downwards", "down"), ("toward the floor", "down"),
])
def test_each_axis_is_read_from_its_words(text, direction):
    assert read(text)[1] == direction


@pytest.mark.parametrize("text, direction", [
    ("forward and to the left", "forward-left"), ("to the left and forward", "forward-left"),
    ("up and right", "right-up"), ("move it to the right and up", "right-up"), ("lift it and go left", "left-up"),
    ("lower it to the right", "down-right"), ("pull it back and down", "backward-down"),
    ("go ahead and lower it", "down-forward"), ("the upper left", "left-up"),
])
def test_two_axes_compose_into_the_mvv_compound(text, direction):
    assert read(text)[1] == direction


def test_a_verb_implies_its_direction_only_when_none_is_named():
    assert read("pull it")[1] == "backward"
    assert read("pull it to the left")[1] == "left"
    assert parse("pull it").confidence < parse("pull it to the left").confidence == 1.0


@pytest.mark.parametrize("text, group", [
    ("move it left a bit", "small"), ("a little to the right", "small"), ("nudge it up", "small"),
    ("push it hard to the right", "large"), ("push forward with force", "large"), ("move back a lot", "large"),
    ("raise it slowly", "slow"), ("lower it steadily", "slow"), ("go left rapidly", "fast"),
    ("move up fast", "fast"), ("jerk it down", "abrupt"), ("push it suddenly forward", "abrupt"),
    ("move it gently to the right", "gentle"), ("lower it carefully", "gentle"),
])
def test_a_modifier_synonym_names_a_modifier_of_its_group(text, group):
    assert GROUP_OF[read(text)[0]] == group


def test_every_mvv_modifier_names_itself_and_every_group_has_two():
    assert sorted(m for words in MODIFIER_GROUPS.values() for m in words) == sorted(vocab.MODIFIERS)
    for modifier in vocab.MODIFIERS:
        assert read(f"move {modifier} left") == (modifier, "left")
    assert read("move left") == ("", "left")  # no modifier word: the empty modifier


@pytest.mark.parametrize("join", sorted(vocab.DIRECTION_JOINS))
def test_every_mvv_phrase_text_reads_as_itself(join):
    wrong = [(p, parse(vocab.phrase_text(*p, join))) for p in vocab.MVV_PHRASES]
    wrong = [(p, r) for p, r in wrong if r.phrase != p or r.refusal is not None or r.confidence != 1.0]
    assert wrong == []


@pytest.mark.parametrize("text, reason", [
    ("left and right", "contradicts itself: 'left', 'right' name opposite directions (left and right)"),
    ("move it up and then down", "contradicts itself"), ("back and forth", "(backward and forward)"),
    ("lift it and drop it", "contradicts itself"),
    ("go up forward and to the left", "names three axes"),
    ("move it", "names a movement ('move') but no direction"), ("push harder", "no direction"),
    ("don't move left", "holds a negation ('dont')"), ("stop pushing forward", "holds a negation ('stop')"),
])
def test_contradictions_movements_without_direction_and_negations_are_refused(text, reason):
    reading = parse(text)
    assert reading.phrase == ("", "") and reason in reading.refusal
    refused = reading.refused(text)
    assert isinstance(refused, CommandRefused) and isinstance(refused, ValueError)
    assert str(refused).startswith(f"{text!r}: refused (confidence ") and "\n" not in str(refused)


@pytest.mark.parametrize("text", ["what's the weather like", "thank you", "thanks a lot", "that's right",
                                  "I'll be right back", "what's up", "calm down", "the lights are on", "",
                                  "where is the left door", "I'm looking forward to lunch",
                                  "the left one is better", "it's up there on the shelf"])
def test_chatter_is_not_a_command(text):
    reading = parse(text)
    assert reading.phrase == ("", "") and reading.refusal is None and 0.0 <= reading.confidence <= 1.0


@pytest.mark.parametrize("text, phrase", [
    ("move it to the rigth", ("", "right")), ("go lfet", ("", "left")), ("move forwrd slowly", ("slowly", "forward")),
    ("lift it upp", ("", "up")), ("push it dwon", ("", "down")), ("go bakward quikly", ("quickly", "backward")),
])
def test_a_misspelling_one_edit_away_reads_as_the_word_with_less_confidence(text, phrase):
    reading = parse(text)
    assert reading.phrase == phrase and 0.5 < reading.confidence < 1.0


def test_common_words_near_command_words_are_not_misspellings():
    assert spelled("light") is None and spelled("dawn") is None and spelled("pack") is None
    assert parse("nice dawn today").phrase == ("", "")  # a misspelt direction alone, no movement: not a command
    assert parse("the lfet one").phrase == ("", "") and parse("the lfet one").confidence < 1.0
    assert edit_distance("rigth", "right") == 1 and edit_distance("lfet", "left") == 1
    assert edit_distance("forwrd", "forward") == 1 and edit_distance("abc", "abc") == 0


def test_tokens_drop_apostrophes_and_split_on_anything_else():
    assert tokens("Don't move—it's RIGHT-up!") == ["dont", "move", "its", "right", "up"]


def test_confidence_is_the_weakest_match_and_two_modifier_groups_halve_it():
    assert parse("move right").confidence == 1.0
    assert parse("move rigth").confidence == pytest.approx(0.8)
    mixed = parse("move left quickly but gently")
    assert mixed.phrase == ("quickly", "left") and mixed.confidence == 0.5


def test_the_everyday_benchmark_meets_the_targets():
    """bench/commands/everyday.csv read by compose: direction exact >= 95 %, no flip, modifier >= 85 %, no
    chatter or refusal line becomes a force."""
    from bench.bench_commands import flipped, load_commands, modifier_ok

    frame = load_commands(REPO / "bench" / "commands" / "everyday.csv")
    readings = [parse(t) for t in frame["text"]]
    commands = ~frame["direction"].isin(["chatter", "refuse"])
    assert commands.sum() >= 80 and (frame["direction"] == "chatter").sum() >= 20
    got = pd.Series([r.phrase[1] if r.refusal is None else "refused" for r in readings])
    assert (got[commands] == frame["direction"][commands]).mean() >= 0.95
    assert not any(flipped(e, g) for e, g in zip(frame["direction"][commands], got[commands]) if g != "refused")
    mods = np.array([modifier_ok(r.phrase[0], a) for r, a in zip(readings, frame["modifiers"])])
    assert mods[commands.to_numpy()].mean() >= 0.85
    assert all(r.refusal is not None or r.phrase == ("", "") for r, c in zip(readings, commands) if not c)
    assert flipped("right", "backward-left") and not flipped("right", "forward-right")


def test_a_word_near_a_verb_is_not_read_as_its_manner():
    """"side" is one edit from "slide" (a verb that implies smoothly): a real word is never a misspelling."""
    assert parse("move to the left side") == parse("move to the left")
    assert parse("retract it").phrase == ("", "backward")

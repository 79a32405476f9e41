"""The vocabulary (docs/method.md §1): the MVV, direction vectors, and how phrases are rendered as text."""

from __future__ import annotations

import numpy as np
import pytest

from forcelang import vocab


def test_the_mvv_is_13_modifiers_by_18_directions_plus_the_empty_phrase():
    assert len(vocab.MODIFIERS) == 12 and len(vocab.DIRECTIONS) == 18
    assert len(vocab.MVV_PHRASES) == 13 * 18 + 1 == 235
    assert ("", "") in vocab.MVV_PHRASES and len(set(vocab.MVV_PHRASES)) == 235


def test_compound_directions_are_unit_vectors_between_their_words():
    np.testing.assert_allclose(vocab.direction_vector("left-up"), np.array([-1.0, 0.0, 1.0]) / np.sqrt(2))
    np.testing.assert_allclose(vocab.direction_vector("forward"), [0.0, 1.0, 0.0])
    assert vocab.direction_words("backward-down") == ["backward", "down"] and vocab.direction_words("") == []


@pytest.mark.parametrize(("join", "text"), [("space", "Move slightly down forward."),
                                            ("and", "Move slightly down and forward.")])
def test_phrase_text_joins_compound_directions_as_asked(join, text):
    assert vocab.phrase_text("slightly", "down-forward", join) == text
    assert vocab.phrase_text("quickly", "", join) == "Move quickly."
    assert vocab.phrase_text("", "", join) == ""  # the empty phrase has no text


def test_an_unknown_join_is_an_error():
    with pytest.raises(ValueError, match="direction join must be one of space, and"):
        vocab.direction_text("left-up", "comma")


def test_force_axes_and_their_colours_share_one_order():
    assert list(vocab.AXIS_COLOURS) == list(vocab.FORCE_AXES) == ["fx", "fy", "fz"]
    assert len(set(vocab.AXIS_COLOURS.values())) == 3

"""The Minimal Viable Vocabulary (docs/method.md §1): modifier and direction words, axes (and their plot colours), and phrase
text rendering.

Everything downstream names words exactly as here. A phrase is a pair ``(modifier, direction)`` where either
word may be ``""``. ``MVV_PHRASES`` enumerates the 13 x 18 + 1 = 235 phrases the decoders choose from.
"""

from __future__ import annotations

import numpy as np

MODIFIERS: tuple[str, ...] = (
    "slightly", "greatly", "smoothly", "sharply", "slowly", "quickly",
    "lightly", "significantly", "softly", "harshly", "gradually", "immediately",
)
DIRECTIONS: tuple[str, ...] = (
    "backward", "backward-down", "backward-left", "backward-right", "backward-up", "down",
    "down-forward", "down-left", "down-right", "forward", "forward-left", "forward-right",
    "forward-up", "left", "left-up", "right", "right-up", "up",
)
PROCEDURES: tuple[str, ...] = ("phrase_to_force", "force_to_phrase")

#: Unit vectors of the simple direction words: +x = right, +y = forward, +z = up.
WORD_VECTORS: dict[str, np.ndarray] = {
    "right": np.array([1.0, 0.0, 0.0]),
    "left": np.array([-1.0, 0.0, 0.0]),
    "forward": np.array([0.0, 1.0, 0.0]),
    "backward": np.array([0.0, -1.0, 0.0]),
    "up": np.array([0.0, 0.0, 1.0]),
    "down": np.array([0.0, 0.0, -1.0]),
}

#: The force columns of a recording, in the x, y, z order of every profile ([Jx, Jy, Jz]).
FORCE_AXES: tuple[str, ...] = ("fx", "fy", "fz")
#: The plot colour of each force axis: report figures and ``forcelang translate`` plots.
AXIS_COLOURS: dict[str, str] = dict(zip(FORCE_AXES, ("tab:red", "tab:green", "tab:blue")))

Phrase = tuple[str, str]  # (modifier, direction), "" = empty word


def direction_words(direction: str) -> list[str]:
    """``"left-up"`` -> ``["left", "up"]``; ``""`` -> ``[]``."""
    return [w for w in direction.split("-") if w]


#: How a compound direction reads as text (params ``embed.direction_join`` / ``metrics.direction_join``):
#: ``space`` = the authors' code ("down forward", docs/method.md §9, the default), ``and`` = docs/method.md §1 ("down and forward").
DIRECTION_JOINS: dict[str, str] = {"space": " ", "and": " and "}
DEFAULT_JOIN = "space"


def _joiner(join: str) -> str:
    try:
        return DIRECTION_JOINS[join]
    except KeyError:
        raise ValueError(f"direction join must be one of {', '.join(DIRECTION_JOINS)}, got {join!r}") from None


def direction_text(direction: str, join: str = DEFAULT_JOIN) -> str:
    """Direction as text: ``"down-forward"`` -> ``"down forward"`` (``join="space"``, the authors' code) or
    ``"down and forward"`` (``join="and"``, docs/method.md §1)."""
    return _joiner(join).join(direction_words(direction))


def word_text(word: str, join: str = DEFAULT_JOIN) -> str:
    """Text of one decoded word: a direction label reads as :func:`direction_text`, anything else as itself."""
    return direction_text(word, join) if word in DIRECTIONS else word


def direction_vector(direction: str) -> np.ndarray:
    """Unit vector of a direction (zero vector for the empty direction)."""
    words = direction_words(direction)
    if not words:
        return np.zeros(3)
    v = sum(WORD_VECTORS[w] for w in words)
    return v / np.linalg.norm(v)


def compound_direction(first: str, second: str = "") -> str:
    """Join two simple direction words into the MVV compound, in the MVV's spelling order.

    ``("forward", "right")`` -> ``"forward-right"``, ``("up", "left")`` -> ``"left-up"``. Raises ``ValueError``
    when the pair has no MVV compound (e.g. ``left`` + ``right``).
    """
    words = [w.strip().lower() for w in (first, second) if w and w.strip()]
    if not words:
        return ""
    if len(words) == 1 or words[0] == words[1]:
        candidate = words[0]
    else:
        candidate = "-".join(sorted(words))
    if candidate not in DIRECTIONS:
        raise ValueError(f"no MVV direction for {first!r} + {second!r} (expected one of {', '.join(DIRECTIONS)})")
    return candidate


def phrase_text(modifier: str, direction: str, join: str = DEFAULT_JOIN) -> str:
    """SBERT rendering of a phrase: ``"Move {modifier} {direction words}."``, the direction words joined as
    ``join`` says (``space``: "Move slightly down forward.", the authors' ``merge_phrase``; ``and``: "Move slightly
    down and forward.", docs/method.md §4).

    No double spaces when a word is empty (the authors' code leaves one, "Move  forward."; the sentence encoders'
    tokenizers split on whitespace, so both spellings give the same tokens); the empty phrase is ``""``.
    """
    parts = [p for p in (modifier, direction_text(direction, join)) if p]
    if not parts:
        return ""
    return "Move " + " ".join(parts) + "."


def phrase_label(modifier: str, direction: str) -> str:
    """A phrase as people read it: its :func:`phrase_text` (``Move quickly left.``), or ``(empty phrase)``."""
    return phrase_text(modifier, direction) or "(empty phrase)"


def _all_phrases() -> tuple[Phrase, ...]:
    phrases = [(m, d) for m in ("",) + MODIFIERS for d in DIRECTIONS]
    return tuple(phrases) + (("", ""),)


#: The 13 x 18 + 1 = 235 phrases of the MVV: every (modifier or none, direction) plus the empty phrase.
MVV_PHRASES: tuple[Phrase, ...] = _all_phrases()

#: Slot vocabularies of the 62-d binary phrase vector: index 0 is the null word.
MODIFIER_SLOT: tuple[str, ...] = ("",) + MODIFIERS + DIRECTIONS  # 31 entries; only "" + modifiers are valid
DIRECTION_SLOT: tuple[str, ...] = ("",) + MODIFIERS + DIRECTIONS
SLOT_SIZE = len(MODIFIER_SLOT)  # 31

"""Everyday robot commands read word by word into MVV phrases: the ``compose`` mapping (docs/translation.md).

Why: a whole-sentence embedding places "left" near "right" and "up" near "down", so the nearest MVV sentence of
"move it to the right" can be "Move slightly left." (docs/method.md §4 is that nearest-phrase mapping, kept as
``translate.method: nearest_phrase``). Here the direction comes only from the words that name axes and the
modifier only from the words that name magnitude or manner (:mod:`forcelang.lexicon`), and a command that
cannot be read safely is refused with its reason instead of guessed.

:func:`parse` gives a :class:`Reading` per text, one of three kinds:

- a command: its MVV phrase and a confidence;
- not a command (no movement verb and no direction word, a question, a statement with "is" and no movement
  verb, chatter): the empty phrase, which
  ``translate`` turns into no force, as the nearest-phrase mapping does below ``translate.sigma``;
- refused (:attr:`Reading.refusal` says why): directions that contradict each other on one axis ("left and
  right"), three axes at once (no MVV direction), a movement with no direction ("push harder"), a negation
  ("don't go left": negation is not parsed, so it is never obeyed).

Confidence, in [0, 1]: the weakest match among the words the answer rests on. A word of the lexicon is 1.0; a word
read through a verb's implication ("pull" as backward, "nudge" as slightly) 0.9; a misspelling ``1 - edits /
length`` (repeated letters dropped, "upp", count 0.9); two modifiers of different groups halve it (the first
named is used). For text that is not a command it is 1.0 less the best score of a misspelt direction word it was
not read as.

Misspellings: a token outside the lexicon of at least four letters, not a common word (:data:`~forcelang.lexicon
.COMMON_WORDS`), that starts with the same letter as one lexicon word and is one edit from it (two from a word of
eight letters or more; an edit is an insertion, a deletion, a substitution or a swap of neighbours) reads as that
word. A direction read only from misspellings needs a movement verb to count.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Iterable

from forcelang import lexicon
from forcelang.vocab import Phrase, compound_direction

EMPTY: Phrase = ("", "")
IMPLIED, REPEATED = 0.9, 0.9  # confidence of a verb's implied word, of a word with a letter repeated
_AXIS = {"right": ("x", 1), "left": ("x", -1), "forward": ("y", 1), "backward": ("y", -1), "up": ("z", 1),
         "down": ("z", -1)}
_AXIS_ORDER = {"x": 0, "y": 1, "z": 2}


class CommandRefused(ValueError):
    """A text that names a movement the MVV cannot state safely; ``str`` is one line: the text and the reason."""

    def __init__(self, text: str, reason: str, confidence: float = 1.0) -> None:
        super().__init__(f"{text!r}: refused (confidence {confidence:.3f}): {reason}")
        self.text, self.reason, self.confidence = text, reason, float(confidence)


@dataclass(frozen=True)
class Reading:
    """What a text says: its MVV phrase (empty for text that is not a command), a confidence in [0, 1], and the
    reason it is refused (None when it is not)."""

    phrase: Phrase
    confidence: float
    refusal: str | None = None

    def refused(self, text: str) -> CommandRefused:
        return CommandRefused(text, self.refusal or "", self.confidence)


@dataclass
class _Words:
    """The command words found in a text, with the confidence of each match."""

    directions: list[tuple[str, float, str]] = field(default_factory=list)  # (direction, confidence, as written)
    implied_directions: list[tuple[str, float, str]] = field(default_factory=list)
    modifiers: list[tuple[str, float, str]] = field(default_factory=list)
    implied_modifiers: list[tuple[str, float, str]] = field(default_factory=list)
    verbs: list[str] = field(default_factory=list)
    negations: list[str] = field(default_factory=list)
    near_miss: float = 0.0  # best score of a misspelt direction word that was not counted


def tokens(text: str) -> list[str]:
    """Lower-case words of ``text``: apostrophes dropped ("don't" -> "dont"), any other non-letter a separator."""
    text = re.sub(r"['\u2019\u2018`]", "", str(text).lower())
    return re.findall(r"[a-z]+", text)


def _entries() -> dict[tuple[str, ...], dict[str, str]]:
    """Every lexicon key as a token tuple -> {kind: value}; an idiom's key holds only the idiom."""
    table: dict[tuple[str, ...], dict[str, str]] = {}

    def add(words: Iterable[str], kind: str, values: dict[str, str] | None = None) -> None:
        for word in words:
            table.setdefault(tuple(word.split()), {})[kind] = (values or {}).get(word, word)

    add(lexicon.DIRECTION_WORDS, "direction", lexicon.DIRECTION_WORDS)
    add(lexicon.MODIFIER_WORDS, "modifier", lexicon.MODIFIER_WORDS)
    add(lexicon.IMPLIED_DIRECTIONS, "implied_direction", lexicon.IMPLIED_DIRECTIONS)
    add(lexicon.IMPLIED_MODIFIERS, "implied_modifier", lexicon.IMPLIED_MODIFIERS)
    add(lexicon.MOVEMENT_VERBS, "verb")
    add(lexicon.NEGATIONS, "negation")
    for idiom, modifier in lexicon.IDIOMS.items():
        table[tuple(idiom.split())] = {"idiom": modifier}
    return table


_TABLE = _entries()
_LONGEST = max(len(k) for k in _TABLE)
#: Single words a misspelling may stand for: the direction, modifier and verb words of four letters or more.
_FUZZY_KEYS = tuple(k[0] for k, kinds in _TABLE.items()
                    if len(k) == 1 and len(k[0]) >= 4 and set(kinds) & {"direction", "modifier", "verb"})


def _collapse(word: str) -> str:
    return re.sub(r"(.)\1+", r"\1", word)


_COLLAPSED = {}
for _key in _FUZZY_KEYS + tuple(k[0] for k in _TABLE if len(k) == 1):
    _COLLAPSED.setdefault(_collapse(_key), set()).add(_key)


def edit_distance(a: str, b: str) -> int:
    """Optimal-string-alignment distance: insertions, deletions, substitutions and swaps of neighbours."""
    prev2, prev = None, list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        row = [i] + [0] * len(b)
        for j, cb in enumerate(b, 1):
            row[j] = min(prev[j] + 1, row[j - 1] + 1, prev[j - 1] + (ca != cb))
            if prev2 is not None and i > 1 and j > 1 and ca == b[j - 2] and a[i - 2] == cb:
                row[j] = min(row[j], prev2[j - 2] + 1)
        prev2, prev = prev, row
    return prev[-1]


@lru_cache(maxsize=4096)
def spelled(token: str) -> tuple[str, float] | None:
    """The lexicon word a token outside the lexicon stands for, with its confidence, or None (module docstring)."""
    if len(token) < 3 or token in lexicon.COMMON_WORDS:
        return None
    same = _COLLAPSED.get(_collapse(token), set())
    if len(same) == 1:
        return next(iter(same)), REPEATED
    if len(token) < 4:
        return None
    limit = 2 if len(token) >= 8 else 1
    best: dict[int, set[str]] = {}
    for key in _FUZZY_KEYS:
        if key[0] != token[0] or abs(len(key) - len(token)) > limit:
            continue
        d = edit_distance(token, key)
        if d <= limit:
            best.setdefault(d, set()).add(key)
    if not best:
        return None
    d = min(best)
    keys = best[d]
    meanings = {tuple(sorted(_TABLE[(k,)].items())) for k in keys}
    if len(meanings) > 1:  # two words of different meaning equally near: not a guess to make
        return None
    key = min(keys)
    return key, 1.0 - d / max(len(token), len(key))


def _scan(words: list[str]) -> _Words:
    found = _Words()
    i = 0
    while i < len(words):
        for n in range(min(_LONGEST, len(words) - i), 0, -1):
            kinds = _TABLE.get(tuple(words[i:i + n]))
            if kinds is not None:
                confidence, written = 1.0, " ".join(words[i:i + n])
                break
        else:
            n, kinds = 1, None
            match = spelled(words[i])
            if match is not None:
                kinds, (confidence, written) = _TABLE[(match[0],)], (match[1], words[i])
        i += n
        if not kinds:
            continue
        if "idiom" in kinds:
            if kinds["idiom"]:
                found.modifiers.append((kinds["idiom"], confidence, written))
            continue
        if "negation" in kinds:
            found.negations.append(written)
        if "direction" in kinds:
            found.directions.append((kinds["direction"], confidence, written))
        if "modifier" in kinds:
            found.modifiers.append((kinds["modifier"], confidence, written))
        if "implied_direction" in kinds:
            found.implied_directions.append((kinds["implied_direction"], confidence * IMPLIED, written))
        if "implied_modifier" in kinds:
            found.implied_modifiers.append((kinds["implied_modifier"], confidence * IMPLIED, written))
        if "verb" in kinds:
            found.verbs.append(written)
    return found


def _listing(items: Iterable[str]) -> str:
    return ", ".join(f"'{w}'" for w in dict.fromkeys(items))


def parse(text: str) -> Reading:
    """The :class:`Reading` of one text (module docstring)."""
    words = tokens(text)
    if not words or words[0] in lexicon.QUESTION_WORDS:
        return Reading(EMPTY, 1.0)
    found = _scan(words)
    if not found.verbs and lexicon.COPULAS.intersection(words):
        return Reading(EMPTY, 1.0)  # a statement about where something is ("the left one is better")
    if found.directions and all(c < 1.0 for _, c, _ in found.directions) and not found.verbs:
        found.near_miss = max(c for _, c, _ in found.directions)
        found.directions = []  # misspelt direction words alone do not make a command
    directions = found.directions or found.implied_directions
    if found.negations and (directions or found.verbs):
        return Reading(EMPTY, 1.0, f"holds a negation ({_listing(found.negations)}); negated or stopped "
                                   "movements are not parsed, say the movement to make")
    if not directions:
        if found.verbs:
            return Reading(EMPTY, 1.0, f"names a movement ({_listing(found.verbs)}) but no direction; say which way "
                                       "(left, right, forward, backward, up, down)")
        return Reading(EMPTY, 1.0 - found.near_miss)
    confidence = min(c for _, c, _ in directions)
    axes: dict[str, set[str]] = {}
    for word, _, _ in directions:
        axes.setdefault(_AXIS[word][0], set()).add(word)
    for named in axes.values():
        if len(named) > 1:
            said = [w for d, _, w in directions if d in named]
            return Reading(EMPTY, confidence, f"contradicts itself: {_listing(said)} name opposite directions "
                                              f"({' and '.join(sorted(named))})")
    if len(axes) > 2:
        return Reading(EMPTY, confidence, f"names three axes ({_listing(w for _, _, w in directions)}); an MVV "
                                          "direction spans at most two")
    simple = [next(iter(axes[a])) for a in sorted(axes, key=_AXIS_ORDER.get)]
    direction = compound_direction(*simple)
    modifiers = found.modifiers or found.implied_modifiers
    modifier = ""
    if modifiers:
        modifier, mod_confidence, _ = modifiers[0]
        if len({lexicon.GROUP_OF[m] for m, _, _ in modifiers}) > 1:
            mod_confidence *= 0.5
        confidence = min(confidence, mod_confidence)
    return Reading((modifier, direction), round(confidence, 3))


def parse_many(texts: Iterable[str]) -> list[Reading]:
    return [parse(t) for t in texts]

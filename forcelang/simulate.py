"""The built-in simulated study: participant folders in the raw layout (docs/method.md §2), made by ``forcelang simulate``.

It sits at the very start of the data flow (``simulate -> data/raw -> ingest``) and stands in for a lab's
recordings so that the pipeline runs out of the box. Everything is drawn from ``numpy.random.default_rng`` seeded
by ``(seed, participant index)``, and floats are written rounded to fixed decimals, so the same seed gives
byte-identical CSV files and adding participants never changes the earlier ones.

What is simulated, per participant:

- traits: strength (the peak force of a plain push), tempo (the length of a plain push), a sensor bias per
  axis, sensor noise, tremor, and a nominal sampling rate of 70-100 Hz (enough for the smooth pulses
  and the 64 Hz grid of docs/method.md §3, and it keeps the shipped data small); the clock is jittered (intervals of
  2-25 ms, log-normal around the nominal one), stamped to the millisecond, and occasionally drops a sample;
- ``phrase_to_force`` (42 trials): trials 0-5 are the six basic directions in a random order without modifier,
  trials 6-41 random compositions (optional modifier + mostly compound direction) rendered as varied natural
  text ("forward and down", "quickly right and down", "to the left and above significantly"). The participant
  pushes a smooth bell/trapezoid pulse whose peak and length follow the modifier's meaning (``MODIFIER_EFFECT``),
  along the named direction with some off-axis leakage;
- ``force_to_phrase`` (42 trials): the robot applies a linear ramp up, sometimes a hold, and a ramp down,
  0.5-15 N over 1-4 s along a random MVV direction; the participant names what they felt: usually the true
  direction, sometimes a neighbouring one, and a modifier chosen from the perceived magnitude and duration.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from forcelang import io, vocab

TRIALS_PER_PROCEDURE = 42
BASIC_DIRECTIONS: tuple[str, ...] = ("left", "forward", "up", "right", "down", "backward")
COMPOUND_DIRECTIONS: tuple[str, ...] = tuple(d for d in vocab.DIRECTIONS if "-" in d)

#: (peak force factor, duration factor, rise fraction of the pulse or None for the participant's habit).
#: Strong words raise the peak, weak words lower it, fast words shorten and slow words lengthen the push;
#: "gradually" rises slowly, "sharply"/"harshly"/"immediately" rise fast.
MODIFIER_EFFECT: dict[str, tuple[float, float, float | None]] = {
    "": (1.0, 1.0, None),
    "greatly": (1.8, 1.05, None),
    "significantly": (1.6, 1.1, None),
    "harshly": (1.9, 0.75, 0.12),
    "sharply": (1.5, 0.55, 0.1),
    "slightly": (0.45, 0.9, None),
    "lightly": (0.5, 0.95, None),
    "softly": (0.45, 1.1, 0.4),
    "smoothly": (0.75, 1.35, 0.5),
    "quickly": (1.1, 0.5, 0.2),
    "immediately": (1.2, 0.5, 0.08),
    "slowly": (0.85, 2.3, 0.4),
    "gradually": (0.9, 2.1, 0.75),
}

#: Words a participant reads or writes for each simple direction (the plain word comes first and most often).
DIRECTION_SYNONYMS: dict[str, tuple[str, ...]] = {
    "forward": ("forward", "ahead", "to the front"),
    "backward": ("backward", "behind", "back", "to the back"),
    "up": ("up", "upward", "above"),
    "down": ("down", "downward", "below"),
    "left": ("left", "leftward", "to the left"),
    "right": ("right", "rightward", "to the right"),
}

FORCE_DECIMALS = 2  # 10 mN, about what a robot wrist force-torque sensor resolves
TIME_DECIMALS = 3  # a millisecond clock; intervals are >= 2 ms, so rounding keeps t strictly increasing


@dataclass(frozen=True, kw_only=True)
class Participant:
    """Traits of one simulated participant and their sensor."""

    strength: float  # N, peak of a plain push
    tempo: float  # s, length of a plain push
    rise: float  # habitual rise fraction of a push (0.5 = symmetric bell)
    bias: np.ndarray  # (3,) N, sensor offset left after taring
    noise: float  # N, white sensor noise (std)
    tremor: float  # fraction of the instantaneous force
    rate: float  # Hz, nominal sampling rate
    accuracy: float  # probability of naming the true direction in force_to_phrase


def simulate_study(out: str | os.PathLike, *, participants: int = 10, seed: int = 0) -> list[Path]:
    """Write ``participants`` folders ``p00``, ``p01``, ... under ``out`` and return their paths."""
    if participants < 1:
        raise ValueError(f"participants must be >= 1, got {participants}")
    width = max(2, len(str(participants - 1)))
    folders = []
    for index in range(participants):
        folder = Path(out) / f"p{index:0{width}d}"
        trials, forces = simulate_participant(np.random.default_rng([seed, index]))
        io.write_csv(folder / "trials.csv", trials)
        io.write_csv(folder / "forces.csv", forces)
        folders.append(folder)
    return folders


def simulate_participant(rng: np.random.Generator) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One participant's ``trials.csv`` and ``forces.csv`` tables (docs/method.md §2 columns, rows in trial order)."""
    person = _draw_participant(rng)
    trial_rows, force_tables = [], []
    for trial, (modifier, direction) in enumerate(_provided_phrases(rng)):
        t, forces = _human_push(rng, person, modifier, direction)
        trial_rows.append(("phrase_to_force", trial, _render(rng, modifier, direction), modifier, direction))
        force_tables.append(_force_table("phrase_to_force", trial, t, forces))
    for trial in range(TRIALS_PER_PROCEDURE):
        t, forces, (modifier, direction) = _robot_trial(rng, person)
        trial_rows.append(("force_to_phrase", trial, _render(rng, modifier, direction), modifier, direction))
        force_tables.append(_force_table("force_to_phrase", trial, t, forces))
    trials = pd.DataFrame(trial_rows, columns=["procedure", "trial", "phrase", "modifier", "direction"])
    return trials, pd.concat(force_tables, ignore_index=True)


def _draw_participant(rng: np.random.Generator) -> Participant:
    return Participant(
        strength=float(np.clip(rng.lognormal(np.log(12.0), 0.35), 4.0, 40.0)),
        tempo=float(np.clip(rng.lognormal(np.log(1.5), 0.2), 0.8, 2.6)),
        rise=float(rng.uniform(0.3, 0.5)),
        bias=rng.normal(0.0, 0.25, size=3),
        noise=float(rng.uniform(0.03, 0.15)),
        tremor=float(rng.uniform(0.01, 0.04)),
        rate=float(rng.uniform(70.0, 100.0)),
        accuracy=float(rng.uniform(0.7, 0.9)),
    )


def _provided_phrases(rng: np.random.Generator) -> list[vocab.Phrase]:
    """The 42 prompts: the basic directions in random order, then random modifier + direction compositions."""
    phrases = [("", d) for d in rng.permutation(BASIC_DIRECTIONS)]
    for _ in range(TRIALS_PER_PROCEDURE - len(phrases)):
        modifier = str(rng.choice(vocab.MODIFIERS)) if rng.random() < 0.8 else ""
        pool = COMPOUND_DIRECTIONS if rng.random() < 0.75 else BASIC_DIRECTIONS
        phrases.append((modifier, str(rng.choice(pool))))
    return [(str(m), str(d)) for m, d in phrases]


def _render(rng: np.random.Generator, modifier: str, direction: str) -> str:
    """Natural text of a phrase: synonyms, either word order of a compound, modifier before or after."""
    words = [
        w if rng.random() < 0.6 else str(rng.choice(DIRECTION_SYNONYMS[w]))
        for w in vocab.direction_words(direction)
    ]
    if len(words) == 2 and rng.random() < 0.5:
        words.reverse()
    text = " and ".join(words)
    if modifier:
        text = f"{modifier} {text}" if rng.random() < 0.5 else f"{text} {modifier}"
    return text


def _rest(rng: np.random.Generator) -> float:
    return float(rng.uniform(0.08, 0.25))


def _clock(rng: np.random.Generator, person: Participant, duration: float) -> np.ndarray:
    """Irregular sample times from 0 to about ``duration``: jittered intervals and occasional dropped samples."""
    n = int(duration * person.rate * 1.5) + 2
    dt = np.clip(rng.lognormal(np.log(1.0 / person.rate), 0.25, size=n), 1.0 / 500.0, 1.0 / 40.0)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    t = t[t <= duration]
    keep = rng.random(t.size) >= 0.01
    keep[0] = True
    return np.round(t[keep], TIME_DECIMALS)


def _human_push(
    rng: np.random.Generator, person: Participant, modifier: str, direction: str
) -> tuple[np.ndarray, np.ndarray]:
    """Sample times and (n, 3) newtons of one push: rest, a smooth pulse along ``direction`` with leakage and
    tremor, rest; plus sensor bias and noise. Plain pushes last ``tempo`` (mostly 1-4 s recorded in all);
    slow words stretch some recordings beyond 4 s."""
    peak_factor, duration_factor, rise = MODIFIER_EFFECT[modifier]
    start = _rest(rng)
    length = float(person.tempo * duration_factor * rng.lognormal(0.0, 0.2))
    t = _clock(rng, person, start + length + _rest(rng))
    rise = person.rise if rise is None else rise
    rise = float(np.clip(rise + rng.normal(0.0, 0.05), 0.05, 0.9))
    plateau = float(rng.uniform(0.0, 0.4)) * (1.0 - rise)
    envelope = _smooth_pulse((t - start) / length, rise=rise, plateau=plateau)

    weights = vocab.direction_vector(direction) * rng.uniform(0.75, 1.25, size=3)
    axis = weights / np.linalg.norm(weights) + rng.normal(0.0, 0.08, size=3)
    peak = person.strength * peak_factor * float(rng.lognormal(0.0, 0.15))
    tremor_hz = rng.uniform(6.0, 12.0, size=3)
    tremor = person.tremor * np.sin(2 * np.pi * tremor_hz * t[:, None] + rng.uniform(0, 2 * np.pi, size=3))
    signal = peak * envelope[:, None] * (axis[None, :] + tremor)
    return t, signal + person.bias + rng.normal(0.0, person.noise, size=signal.shape)


def _smooth_pulse(u: np.ndarray, *, rise: float, plateau: float) -> np.ndarray:
    """0 -> 1 -> 0 on u in [0, 1]: raised-cosine rise over ``rise``, a flat ``plateau``, raised-cosine fall."""
    fall = 1.0 - rise - plateau
    up = 0.5 - 0.5 * np.cos(np.pi * np.clip(u / rise, 0.0, 1.0))
    down = 0.5 + 0.5 * np.cos(np.pi * np.clip((u - rise - plateau) / fall, 0.0, 1.0))
    return np.where(u < rise + plateau, up, down) * ((u >= 0.0) & (u <= 1.0))


def _robot_trial(rng: np.random.Generator, person: Participant) -> tuple[np.ndarray, np.ndarray, vocab.Phrase]:
    """A robot ramp (up, optional hold, down) along a random MVV direction and the words the participant chose."""
    direction = str(rng.choice(vocab.DIRECTIONS))
    magnitude = float(rng.uniform(0.5, 15.0))
    duration = float(rng.uniform(1.0, 4.0))
    hold = float(rng.uniform(0.2, 0.6)) if rng.random() < 0.5 else 0.0
    up = float(rng.uniform(0.2, 0.8)) * (1.0 - hold)
    start = _rest(rng)
    t = _clock(rng, person, start + duration + _rest(rng))
    u = (t - start) / duration
    ramp = np.interp(u, [0.0, up, up + hold, 1.0], [0.0, 1.0, 1.0, 0.0], left=0.0, right=0.0)
    # The hand resists the robot a little, so the sensor shows some tremor on top of the commanded ramp.
    command = magnitude * ramp[:, None] * vocab.direction_vector(direction)[None, :]
    tremor = person.tremor * 0.5 * magnitude * ramp[:, None] * rng.normal(0.0, 1.0, size=(t.size, 3))
    forces = command + tremor + person.bias + rng.normal(0.0, person.noise, size=command.shape)
    return t, forces, _perceived_phrase(rng, person, direction, magnitude, duration, rise=up * duration)


def _perceived_phrase(
    rng: np.random.Generator, person: Participant, direction: str, magnitude: float, duration: float, *, rise: float
) -> vocab.Phrase:
    """The participant's words for a robot motion: direction (or a neighbour of it) and a modifier."""
    if rng.random() >= person.accuracy:
        direction = _neighbour(rng, direction)
    felt_magnitude = magnitude * float(rng.lognormal(0.0, 0.25))
    felt_duration = duration * float(rng.lognormal(0.0, 0.15))
    if felt_magnitude > 10.0:
        modifier = "sharply" if felt_duration < 1.8 else str(rng.choice(["greatly", "significantly", "harshly"]))
    elif felt_magnitude < 3.0:
        modifier = str(rng.choice(["slightly", "lightly", "softly"]))
    elif felt_duration < 1.7:
        modifier = str(rng.choice(["quickly", "immediately"]))
    elif felt_duration > 3.2:
        modifier = "gradually" if rise > 0.6 * duration else "slowly"
    else:
        modifier = str(rng.choice(["", "", "smoothly"]))
    return modifier, direction


def _neighbour(rng: np.random.Generator, direction: str) -> str:
    """A direction 45 degrees away (a compound and one of its words, or a compound sharing a word)."""
    v = vocab.direction_vector(direction)
    near = [d for d in vocab.DIRECTIONS if d != direction and float(vocab.direction_vector(d) @ v) > 0.6]
    return str(rng.choice(near))


def _force_table(procedure: str, trial: int, t: np.ndarray, forces: np.ndarray) -> pd.DataFrame:
    # "+ 0.0" turns the -0.0 that rounding leaves into 0.0, so no "-0.0" appears in the files.
    rounded = np.round(forces, FORCE_DECIMALS) + 0.0
    return pd.DataFrame(
        {
            "procedure": procedure,
            "trial": trial,
            "t": t,
            "fx": rounded[:, 0],
            "fy": rounded[:, 1],
            "fz": rounded[:, 2],
        }
    )

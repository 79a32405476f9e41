"""The Python API behind ``forcelang translate`` and ``forcelang describe``: trained translators used on new input.

Where it sits: at the end of the data flow, ``train_{b,s}@MODEL -> models/<MODEL>/ -> ForceLanguage``.
``translate`` maps an open-vocabulary text to its MVV phrase as ``translate.method`` says (:mod:`forcelang.mapping`:
``compose`` reads the command word by word and refuses what it cannot read safely, raising
:class:`CommandRefused`; ``nearest_phrase`` is docs/method.md §4, SBERT similarity above ``translate.sigma``), text
that is not a command to the empty phrase, and the phrase to a force profile in newtons (the model's steps, 256 by
default), with the mapping's confidence;
``describe`` reads a force recording, preprocesses it exactly as the pipeline does (``preprocess.*``) and returns
the model's phrase.

Units: models work in the pipeline's scaled units. A predicted impulse is mapped back to newtons with a reference
scale, the median participant scale of the normalize stage (``paths.norm_stats`` of the project that
trained the model), i.e. a typical participant's strength. A recording to describe is divided by its own statistic
(its largest |F| for ``preprocess.normalize: max_abs``, its RMS for ``rms``, 1 for ``none``): one recording is
treated as one participant, as the normalize stage treats each participant's trials. The empty phrase yields a zero
profile: it means "no instruction", the paper's "minimal force output", and the training data need not hold it
(neither the simulated nor the digitized data do).

What ``describe`` refuses rather than answer (the model would be handed an all-zero input and still name a
phrase): a recording is *too short* with fewer than 2 samples in the window ``[t0, T)`` the pipeline keeps
(``t0`` its first sample, ``T = preprocess.duration``; ``[t0, T]`` with ``preprocess.trim: inclusive``), and has
*no force* when its largest ``|F|`` over the kept samples but the last (which the pipeline sets to rest) is at most
:data:`NO_FORCE` newtons. Either is a problem naming the file and trial (:class:`RawDataError` from
``describe_csv``, ``ValueError`` from ``describe``), never a phrase.

Example::

    fl = ForceLanguage.load("models", "DAE_S")
    result = fl.translate("move to the right and up")   # result.phrase == ("", "right-up"); result.force (256, 3) N
    fl.translate("left and right")   # CommandRefused: 'left and right': refused (confidence 1.000): contradicts ...
    for d in ForceLanguage.load("models", "DAE_B").describe_csv("push.csv"):
        print(d)                                                 # push.csv: Move right and up. ('', 'right-up')
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import pandas as pd

from forcelang import io, mapping, sbert
from forcelang.commands import CommandRefused, Reading
from forcelang.models import Translator, load_model
from forcelang.phrases import PhraseTable
from forcelang.preprocess import (median_scale, participant_scales, predicted_force, preprocess_recording,
                                  resample_trial)
from forcelang.rawdata import Problem, RawDataError, read_forces
from forcelang.schemas import FORCES_COLUMNS, SAMPLE_COLUMNS
from forcelang.vocab import AXIS_COLOURS, Phrase, phrase_label

if TYPE_CHECKING:
    from sentence_transformers import SentenceTransformer

EMPTY: Phrase = ("", "")
#: The largest |F| (N) of a recording that holds no force: a micronewton is far below any sensor's noise.
NO_FORCE = 1e-6
_AXES = SAMPLE_COLUMNS[1:]  # fx, fy, fz


@dataclass(frozen=True)
class TranslationResult:
    """One text translated: its MVV phrase, the mapping's confidence in [0, 1] (:mod:`forcelang.mapping`), the
    ``translate.method`` that mapped it, and the force profile."""

    text: str
    phrase: Phrase
    confidence: float
    method: str
    t: np.ndarray  # (steps,) s
    force: np.ndarray  # (steps, 3) N: fx, fy, fz
    impulse: np.ndarray  # (steps, 3) N·s: Jx, Jy, Jz

    @property
    def phrase_text(self) -> str:
        return phrase_label(*self.phrase)

    def frame(self) -> pd.DataFrame:
        """The profile as a table with columns ``t, fx, fy, fz``."""
        return pd.DataFrame({"t": self.t, **{a: self.force[:, i] for i, a in enumerate(_AXES)}})


@dataclass(frozen=True)
class Description:
    """The phrase a model gives one recording; ``procedure``/``trial`` name the trial of a raw ``forces.csv``."""

    source: str
    phrase: Phrase
    procedure: str | None = None
    trial: int | None = None

    def __str__(self) -> str:
        where = self.source if self.trial is None else f"{self.source} {self.procedure} trial {self.trial}"
        return f"{where}: {phrase_label(*self.phrase)} {self.phrase!r}"


class ForceLanguage:
    """A trained translator with the params it is used with: ``translate`` text, ``describe`` force recordings."""

    def __init__(self, *, translator: Translator, params: Mapping[str, Any], reference_scale: float) -> None:
        if not np.isfinite(reference_scale) or reference_scale <= 0:
            raise ValueError(f"reference_scale must be a positive number of newtons, got {reference_scale}")
        self.translator = translator
        self.params = params
        self.reference_scale = float(reference_scale)
        self._encoder: SentenceTransformer | None = None
        self._table: PhraseTable | None = None

    @classmethod
    def load(
        cls,
        models_dir: str | os.PathLike = "models",
        model: str = "DAE_S",
        *,
        params: Mapping[str, Any] | str | os.PathLike | None = None,
        reference_scale: float | None = None,
    ) -> "ForceLanguage":
        """The model in ``models_dir/model`` (written by the ``train_{b,s}@<model>`` stage of ``dvc repro``).

        ``params``: a dict or a params.yaml path; default the ``params.yaml`` beside ``models_dir`` (the project
        root). ``reference_scale`` (N) maps predictions to newtons; default the median scale in that project's
        ``paths.norm_stats``.

        Without a trained model in ``models_dir/model``: ``FileNotFoundError`` naming the stage that trains it when
        ``params`` declares the model (``models: binary`` -> ``train_b@<model>``, ``sbert`` -> ``train_s``), else
        :class:`~forcelang.io.InputError` listing the declared ones (no stage would train it).
        """
        models_dir = Path(models_dir)
        root = models_dir.resolve().parent
        folder = models_dir / model
        source = "params.yaml"
        if params is None or isinstance(params, (str, os.PathLike)):
            source = str(params or root / "params.yaml")
            params = io.load_params(source)
        if not (folder / "config.json").is_file():
            stages = {name: "train_s" if section == "sbert" else "train_b"
                      for section, names in (params.get("models") or {}).items() for name in names or {}}
            if model not in stages:
                raise io.InputError(f"{model} is not a model {source} declares (declared: "
                                    f"{', '.join(stages) or 'none'}); declare it under models: binary or "
                                    "models: sbert, or pick a declared one")
            raise FileNotFoundError(f"{folder}: no trained model; run `dvc repro {stages[model]}@{model}` first "
                                    f"(or pass --models-dir)")
        translator = load_model(folder)
        if reference_scale is None:
            reference_scale = median_scale(root / params["paths"]["norm_stats"])
        return cls(translator=translator, params=params, reference_scale=reference_scale)

    # ---- settings
    @property
    def duration(self) -> float:
        return float(self.params["preprocess"]["duration"])

    @property
    def steps(self) -> int:
        """Steps per axis of the model's profiles (``preprocess.steps`` of the data it was fitted on)."""
        return int(self.translator.force_dim_) // 3

    @property
    def trim(self) -> str:
        return str(self.params["preprocess"]["trim"])

    @property
    def normalize(self) -> str:
        return str(self.params["preprocess"]["normalize"])

    # ---- text -> phrase -> force
    def phrase_table(self) -> PhraseTable:
        """The MVV candidates for open vocabulary: the 235 MVV phrases rendered with ``translate.direction_join``
        ("Move slightly down and forward.", as the authors' ``arbitrary_sentence_warpper``) and encoded with
        ``embed.sbert_model``; an SBERT model's own table when it was made that way."""
        if self._table is None:
            join = str(self.params["translate"]["direction_join"])
            own = self._own_table()
            encoder = self.encoder()
            if own is not None and own.join == join and own.model == sbert.encoder_name(encoder):
                self._table = own
            else:
                self._table = PhraseTable.encode(encoder, join=join)
        return self._table

    def _own_table(self) -> PhraseTable | None:
        """An SBERT model's own phrase table (None for a binary model)."""
        vectors = self.translator.phrase_vectors
        return vectors if isinstance(vectors, PhraseTable) else None

    def encoder(self) -> "SentenceTransformer":
        if self._encoder is None:
            name = str(self.params["embed"]["sbert_model"])
            self._encoder = sbert.load_encoder(name)
            own = self._own_table()
            if own is not None and own.model != sbert.model_id(name):
                warnings.warn(f"model {self.translator.name} was trained with phrase vectors of {own.model!r} but "
                              f"embed.sbert_model is {name!r}; open-vocabulary similarities compare the two",
                              stacklevel=2)
        return self._encoder

    @property
    def method(self) -> str:
        """How text maps to a phrase (``translate.method``)."""
        return mapping.method_of(self.params["translate"])

    def map_texts(self, texts: Sequence[str]) -> list[Reading]:
        """The ``translate.method`` reading of each text: its phrase (empty for text that is not a command), its
        confidence, and why it is refused (None when it is not)."""
        return mapping.map_texts(list(texts), self.params["translate"], encoder=self.encoder, table=self.phrase_table)

    def phrase_to_force(self, phrases: Sequence[Phrase]) -> tuple[np.ndarray, np.ndarray]:
        """Force (n, steps, 3) in N and impulse (n, steps, 3) in N·s of each phrase; zeros for the empty phrase."""
        phrases = [tuple(p) for p in phrases]
        if not phrases:
            return np.zeros((0, self.steps, 3)), np.zeros((0, self.steps, 3))
        impulse = np.zeros((len(phrases), 3 * self.steps))
        asked = [i for i, p in enumerate(phrases) if p != EMPTY]
        if asked:
            impulse[asked] = self.translator.phrase_to_force([phrases[i] for i in asked])
        impulse *= self.reference_scale
        force = predicted_force(impulse, duration=self.duration, options=self.params["translate"])
        return force.transpose(0, 2, 1), impulse.reshape(len(phrases), 3, self.steps).transpose(0, 2, 1)

    def translate_each(self, texts: Sequence[str]) -> list[TranslationResult | CommandRefused]:
        """Each text's translation, or the :class:`CommandRefused` that says why it has none."""
        readings = self.map_texts(texts)
        accepted = [i for i, r in enumerate(readings) if r.refusal is None]
        force, impulse = self.phrase_to_force([readings[i].phrase for i in accepted])
        t = np.linspace(0.0, self.duration, self.steps)
        out: list[TranslationResult | CommandRefused] = [r.refused(str(text)) for text, r in zip(texts, readings)]
        for k, i in enumerate(accepted):
            out[i] = TranslationResult(text=str(texts[i]), phrase=readings[i].phrase,
                                       confidence=float(readings[i].confidence), method=self.method, t=t,
                                       force=force[k], impulse=impulse[k])
        return out

    def translate_many(self, texts: Sequence[str]) -> list[TranslationResult]:
        """The translation of each text; raises the :class:`CommandRefused` of the first text refused."""
        results = self.translate_each(texts)
        for result in results:
            if isinstance(result, CommandRefused):
                raise result
        return results  # type: ignore[return-value]

    def translate(self, text: str) -> TranslationResult:
        return self.translate_many([text])[0]

    # ---- force -> phrase
    def describe(self, t: np.ndarray, forces: np.ndarray, *, scale: float | None = None) -> Phrase:
        """The phrase of one recording: ``t`` (n,) s, ``forces`` (n, 3) N; ``scale`` defaults to the recording's
        own ``preprocess.normalize`` statistic. Raises ValueError for a recording too short or without force."""
        t, forces = np.asarray(t, dtype=float), np.asarray(forces, dtype=float)
        resample_trial(t, forces, duration=self.duration, steps=self.steps, trim=self.trim)  # its own checks
        problem = self.recording_problem(t, forces)
        if problem:
            raise ValueError(problem)
        return self._describe([(t, forces)], scale=scale)[0]

    def recording_problem(self, t: np.ndarray, forces: np.ndarray) -> str | None:
        """Why a recording (valid for :func:`resample_trial`) cannot be described -- too short, no force (the rule
        in the module docstring) -- or None."""
        t, forces = np.asarray(t, dtype=float), np.asarray(forces, dtype=float)
        kept = int(np.searchsorted(t, self.duration, side="left" if self.trim == "strict" else "right"))
        window = f"[{t[0]:g}, {self.duration:g}{')' if self.trim == 'strict' else ']'} s"
        if kept < 2:
            return (f"too short: {kept} sample(s) within {window}, expected at least 2; record a longer push "
                    "(nothing to describe)")
        peak = float(np.abs(forces[:kept - 1]).max())
        if peak <= NO_FORCE:
            return (f"no force: largest |F| {peak:g} N within {window} (at most {NO_FORCE:g} N); "
                    "nothing to describe")
        return None

    def describe_csv(self, path: str | os.PathLike) -> list[Description]:
        """Describe a CSV of ``t,fx,fy,fz`` (one recording) or a raw ``forces.csv`` (every trial in it, all scaled
        by the file's statistic, as the normalize stage scales one participant's trials).

        The file is checked by the forces-table validator ingest uses, and each recording for being too short or
        without force; raises :class:`RawDataError` listing every problem.
        """
        path = Path(path)
        recordings = read_recordings(path)
        problems = []
        for procedure, trial, t, forces in recordings:
            try:
                resample_trial(t, forces, duration=self.duration, steps=self.steps, trim=self.trim)
                problem = self.recording_problem(t, forces)
            except ValueError as err:
                problem = str(err)
            if problem:
                where = "" if trial is None else f"{procedure} trial {trial}: "
                problems.append(Problem(str(path), None, None, f"{where}{problem}", procedure=procedure, trial=trial))
        if problems:
            raise RawDataError(problems, summary=f"problem(s) in {path}")
        phrases = self._describe([(t, forces) for _, _, t, forces in recordings])
        return [Description(source=str(path), phrase=phrase, procedure=procedure, trial=trial)
                for (procedure, trial, _, _), phrase in zip(recordings, phrases)]

    def _describe(self, recordings: Sequence[tuple[np.ndarray, np.ndarray]], *,
                  scale: float | None = None) -> list[Phrase]:
        """Phrases of (t, forces) recordings scaled together; each already checked by :meth:`recording_problem`."""
        if scale is None and self.normalize == "dataset_max_abs":
            scale = self.reference_scale  # one scale for the whole data set: the training data's, not the recording's
        if scale is None:
            scale = recording_scale([forces for _, forces in recordings], self.normalize)
        inputs = np.stack([preprocess_recording(t, forces, scale=scale, duration=self.duration, steps=self.steps,
                                                trim=self.trim) for t, forces in recordings])
        return list(self.translator.force_to_phrase(inputs))


def recording_scale(forces: Sequence[np.ndarray], method: str) -> float:
    """The normalize stage's statistic over the samples of ``forces`` (one participant's recordings)."""
    table = pd.DataFrame({"participant": ["recording"] * len(forces)})
    for i, axis in enumerate(_AXES):
        table[axis] = [np.asarray(f, dtype=float)[:, i] for f in forces]
    return float(participant_scales(table, method)["scale"].iloc[0])


# ------------------------------------------------------------------------------------------ reading recordings


def read_recordings(path: str | os.PathLike) -> list[tuple[str | None, int | None, np.ndarray, np.ndarray]]:
    """``(procedure, trial, t (n,), forces (n, 3))`` per recording of a CSV, checked by the forces-table validator
    that ingest uses (:func:`forcelang.rawdata.read_forces`); the file is only read.

    A file whose header names neither ``procedure`` nor ``trial`` is one recording with columns ``t,fx,fy,fz``
    (procedure and trial None); otherwise it must be a raw ``forces.csv`` (docs/method.md §2) and each trial is one recording,
    in (procedure, trial) order. Problems name this file, its rows and columns; raises :class:`RawDataError`
    listing all of them.
    """
    path = Path(path)
    if not path.is_file():
        expected = f"{','.join(SAMPLE_COLUMNS)} or {','.join(FORCES_COLUMNS)}"
        raise RawDataError([Problem(str(path), None, None, f"no such file: expected a CSV with columns {expected}")],
                           summary=f"problem(s) in {path}")
    forces, problems = read_forces(path.read_bytes(), source=path, layout="either")
    if not problems and forces.empty:
        problems = [Problem(str(path), None, None, f"no samples: expected data rows {','.join(forces.columns)} "
                                                   "after the header")]
    if problems:
        raise RawDataError(problems, summary=f"problem(s) in {path}")
    if "trial" not in forces:
        return [(None, None, forces["t"].to_numpy(), forces[list(_AXES)].to_numpy())]
    return [(str(procedure), int(trial), samples["t"].to_numpy(), samples[list(_AXES)].to_numpy())
            for (procedure, trial), samples in forces.groupby(["procedure", "trial"], sort=True)]


# ------------------------------------------------------------------------------------------------- outputs


def slug(text: str, *, taken: set[str] | None = None) -> str:
    """A file name stem for ``text`` (lower-case words joined by '-', at most 60 characters), unique in ``taken``."""
    base = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:60].strip("-") or "text"
    name, n = base, 2
    while taken is not None and name in taken:
        name, n = f"{base}-{n}", n + 1
    if taken is not None:
        taken.add(name)
    return name


def write_profile(result: TranslationResult, out_dir: str | os.PathLike, name: str) -> tuple[Path, Path]:
    """``out_dir/<name>.csv`` (t, fx, fy, fz in N) and ``out_dir/<name>.png`` (the three axes over time)."""
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, no global figure state

    out_dir = Path(out_dir)
    csv_path, png_path = out_dir / f"{name}.csv", out_dir / f"{name}.png"
    frame = result.frame()
    io.write_csv(csv_path, frame)
    fig = Figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.add_subplot()
    for axis, colour in AXIS_COLOURS.items():
        ax.plot(frame["t"], frame[axis], color=colour, label=axis)
    ax.axhline(0.0, color="0.6", linewidth=0.8)
    ax.set(xlim=(0.0, float(frame["t"].iloc[-1])), xlabel="t (s)", ylabel="force (N)",
           title=f"{result.text} -> {result.phrase_text}")
    ax.legend(loc="upper right")
    with io.atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return csv_path, png_path

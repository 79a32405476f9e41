"""The schema of ``params.yaml``, checked before a stage does any work: by every ``python -m stages.NAME``
(``stages/__init__.py``, :func:`check_stage`) and by ``forcelang check-params``.

A problem is one line that names the file and the key, and says what the key takes::

    params.yaml: DAE_B.lr: expected a number > 0, got 'abc'
    params.yaml: preprocess.steps: expected an integer >= 2, got 0
    params.yaml: DAE_B.lamda: unknown key; DAE_B (architecture dae) takes hidden, latent_dim, ..., lambda, ...

What is checked:

- the sections this module knows (:data:`SECTIONS`), strictly: every key there, each of its type (a YAML ``1`` is
  a number, ``"1"`` is not; ``yes`` is true), none other;
- ``models``, and each declared model's section against its architecture's hyperparameters: the keyword arguments
  of ``MODEL.__init__`` in ``forcelang/models/<architecture>.py``, their annotations and constraints
  (:func:`forcelang.models.hyperparameters`), read there, never copied here;
- what holds between keys (:func:`_across`): ``translate.savgol_window`` against ``savgol_order`` and
  ``preprocess.steps``.

A section it does not know passes unchecked, so that a tool or a newer stage can keep its own section in the file.
To check one, declare it as a :class:`Section` below and add it to :data:`SECTIONS` (a key's type: ``int``,
``float``, ``bool``, ``str``, ``Literal[...]``, ``list[...]``, a nested :class:`Section`; its constraints in
``Annotated[..., Ge(1)]``). The messages are written from the types (:func:`describe`), so a new key needs no text.

Nothing here imports torch, scikit-learn or MLflow (the model sections are read from the source files), so that a
stage checks its params in a fraction of a second, before its own imports.
"""

from __future__ import annotations

import collections.abc
import functools
import os
import sys
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Sequence

from annotated_types import Ge, Gt, Interval, Le, Lt, MinLen
from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError, create_model
from pydantic.fields import FieldInfo

from forcelang import io, vocab
from forcelang.mapping import METHODS
from forcelang.models import ENCODINGS, hyperparameters
from forcelang.phrases import BINARY_VECTORS
from forcelang.pool import BACKENDS
from forcelang.preprocess import DIFFERENTIATORS, NORMALIZE_METHODS, TRIMS
from forcelang.splits import SETTINGS

#: ``train``'s choices, as ``forcelang.models.training`` (which imports torch) and ``forcelang.mlflow_model`` (which
#: imports MLflow) define them; tests/test_params_schema.py checks that they are the same.
PRECISION_SETTINGS = ("auto", "fp32", "bf16")
RANDOM_DRAWS = ("torch", "lanes16")
DEVICE_SETTINGS = ("auto", "cpu", "cuda")
MLFLOW_ENCODERS = ("reference", "bundle")


class Says:
    """What a key takes, in words, where its type alone would say it poorly (``Annotated[str, ..., Says(...)]``)."""

    def __init__(self, words: str) -> None:
        self.words = words


Text = Annotated[str, MinLen(1)]
Count = Annotated[int, Ge(1)]
Positive = Annotated[float, Gt(0)]
Join = Literal[tuple(vocab.DIRECTION_JOINS)]
Scheduler = Annotated[Annotated[str, StringConstraints(pattern=r"^(tcp://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5})?$")]
                      | None, Says("empty or a scheduler address tcp://HOST:PORT")]


class Section(BaseModel):
    """A params section: exactly these keys, each of its type (no conversion: ``"16"`` is no integer)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Data(Section):
    raw_dir: Text
    procedures: Annotated[list[Literal[vocab.PROCEDURES]], MinLen(1)]
    on_invalid: Literal["fail", "skip"]
    max_force_newtons: Positive


class Preprocess(Section):
    normalize: Literal[NORMALIZE_METHODS]
    trim: Literal[TRIMS]
    duration: Positive
    steps: Annotated[int, Ge(2)]


class Embed(Section):
    sbert_model: Text
    direction_join: Join
    batch_size: Count


class Metrics(Section):
    sbert_model: Text
    direction_join: Join


class Binary(Section):
    vector: Literal[BINARY_VECTORS]


class Train(Section):
    threads: Count
    precision: Literal[PRECISION_SETTINGS]
    random_draws: Literal[RANDOM_DRAWS]
    device: Literal[DEVICE_SETTINGS]
    batched: Literal["auto"] | bool


class Dask(Section):
    scheduler: Scheduler
    connect_timeout: Positive


class InDistribution(Section):
    seeds: Count
    test_fraction: Annotated[float, Interval(gt=0, lt=1)]


class HeldOutWords(Section):
    words: Literal["all"] | Annotated[list[str], MinLen(1)]


class Loso(Section):
    participants: Literal["all"] | Annotated[list[str | int], MinLen(1)]


class Eval(Section):
    settings: Annotated[list[Literal[SETTINGS]], MinLen(1)]
    seed: Annotated[int, Ge(0)]  # numpy's default_rng([seed, i]) takes no negative seed
    workers: Literal["auto"] | Count
    backend: Literal[BACKENDS]
    dask: Dask
    in_distribution: InDistribution
    ood_modifier: HeldOutWords
    ood_direction: HeldOutWords
    loso: Loso


class Translate(Section):
    method: Literal[METHODS]
    sigma: Annotated[float, Interval(ge=-1, le=1)]
    direction_join: Join
    differentiator: Literal[DIFFERENTIATORS]
    savgol_window: Count
    savgol_order: Annotated[int, Ge(0)]
    smooth: Count


class Tracking(Section):
    enabled: bool
    experiment: Text
    on_error: Literal["warn", "fail"]


class MlflowModels(Section):
    log: bool
    register_: bool = Field(alias="register")  # a key named as an attribute of pydantic's class takes an alias
    encoder: Literal[MLFLOW_ENCODERS]


class Paths(Section):
    trials: Text
    ingest_issues: Text
    normalized: Text
    norm_stats: Text
    profiles: Text
    index: Text
    phrase_embeddings: Text
    word_embeddings: Text
    splits: Text
    eval: Text
    checkpoints: Text
    models: Text
    roundtrip: Text
    published: Text
    report: Text


#: Every section this module checks, by its name in params.yaml (``models`` and the model sections: see above).
SECTIONS: dict[str, type[Section]] = {
    "data": Data, "preprocess": Preprocess, "embed": Embed, "metrics": Metrics, "binary": Binary, "train": Train,
    "eval": Eval, "translate": Translate, "tracking": Tracking, "mlflow_models": MlflowModels, "paths": Paths,
}


class ParamsError(io.InputError):
    """Problems with a params file, each one line naming the file and the key (:attr:`problems`); the CLI prints one
    ``error:`` line per problem (``summary``: what their count line says), a stage one ``forcelang:`` line each."""

    def __init__(self, source: str, problems: Sequence[str]) -> None:
        self.problems = [f"{source}: {p}" for p in problems]
        self.summary = f"problem(s) in {source}"
        super().__init__("; ".join(self.problems))


def load(path: str | os.PathLike = "params.yaml", overlays: Sequence[str | os.PathLike] = ()) -> dict[str, Any]:
    """The params of ``path`` with each file of ``overlays`` laid over them (a key an overlay sets replaces the
    file's, as ``dvc exp run -S`` sets it), checked (:func:`check`); a :class:`ParamsError` or
    :class:`~forcelang.io.InputError` names the first file and every problem."""
    files = [Path(path), *map(Path, overlays)]
    params: dict[str, Any] = {}
    for file in files:
        if not file.is_file():
            raise io.InputError(f"{file}: no such file" + ("; run in the project root" if file.name == "params.yaml"
                                                           and file == files[0] else ""))
        params = _laid_over(params, io.load_params(file))
    check(params, " + ".join(map(str, files)))
    return params


def check(params: Mapping[str, Any], source: str = "params.yaml") -> None:
    """Raise a :class:`ParamsError` listing every problem of ``params`` (module docstring), the file named
    ``source``; return None when there is none."""
    models, problems = _declared(params)
    fields: dict[str, Any] = {name: (section, ...) for name, section in SECTIONS.items()}
    for i, (name, architecture) in enumerate(models.items()):
        fields[f"model_{i}"] = (model_section(architecture), Field(alias=name))
    schema = create_model("Params", __config__=ConfigDict(extra="allow", strict=True), **fields)
    try:
        schema.model_validate(params)
    except ValidationError as err:
        problems += _lines(err, params, schema)
    else:
        problems += _across(params)
    if problems:
        raise ParamsError(source, problems)


def check_stage(path: str | os.PathLike = "params.yaml") -> None:
    """``python -m stages.NAME``: the project's params checked before the stage imports or starts anything; each
    problem one line on stderr (``forcelang: params.yaml: KEY: ...``), then exit status 1."""
    try:
        load(path)
    except io.InputError as err:
        for line in getattr(err, "problems", [str(err)]):
            print(f"forcelang: {' '.join(line.split())}", file=sys.stderr)
        raise SystemExit(1) from None


@functools.cache
def model_section(architecture: str) -> type[Section]:
    """The :class:`Section` of a model of ``architecture``: its hyperparameters, by their params keys."""
    fields = {f"key_{i}": (h.annotation, Field(alias=h.key) if h.required else Field(h.default, alias=h.key))
              for i, h in enumerate(hyperparameters(architecture).values())}
    return create_model(f"Section_{architecture}", __base__=Section, **fields)


def describe(annotation: Any, constraints: Sequence[Any] = ()) -> str:
    """What a value of ``annotation`` is, in words: ``an integer >= 1``, ``'auto' or an integer >= 1``, ``one of
    fail, skip``, ``a non-empty list of strings``."""
    constraints = list(constraints)
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Annotated:
        return describe(args[0], [*annotation.__metadata__, *constraints])
    said = next((c.words for c in constraints if isinstance(c, Says)), None)
    if said:
        return said
    if origin in (typing.Union, types.UnionType):
        return " or ".join(describe(a) for a in args)
    if origin is Literal:
        return repr(args[0]) if len(args) == 1 else "one of " + ", ".join(map(str, args))
    if origin in (list, tuple, collections.abc.Sequence):
        empty = "non-empty " if any(isinstance(c, MinLen) and c.min_length >= 1 for c in constraints) else ""
        return f"a {empty}list of {_plural(args[0]) if args else 'values'}"
    return _noun(annotation, constraints, plural=False)


def _plural(annotation: Any) -> str:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Annotated:
        return _noun(args[0], annotation.__metadata__, plural=True)
    if origin is Literal:
        return ", ".join(map(str, args))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_plural(a) for a in args)
    return _noun(annotation, (), plural=True)


_NOUNS = {int: ("an integer", "integers"), float: ("a number", "numbers"), str: ("a string", "strings"),
          bool: ("true or false", "true or false"), type(None): ("null", "null"), Any: ("any value", "any values")}


def _noun(annotation: Any, constraints: Sequence[Any], *, plural: bool) -> str:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "a section of " + ", ".join(f.alias or n for n, f in annotation.model_fields.items())
    one, many = _NOUNS.get(annotation, (f"a {getattr(annotation, '__name__', annotation)}",) * 2)
    words = [many if plural else one]
    for c in constraints:
        if isinstance(c, MinLen) and annotation is str:
            words = [("non-empty " if plural else "a non-empty ") + (many if plural else one.removeprefix("a "))]
        elif isinstance(c, Interval):
            low = f"[{c.ge}" if c.ge is not None else f"({c.gt}" if c.gt is not None else "(-inf"
            high = f"{c.le}]" if c.le is not None else f"{c.lt})" if c.lt is not None else "inf)"
            words.append(f"in {low}, {high}")
        elif isinstance(c, (Ge, Gt, Le, Lt)):
            sign, bound = {Ge: (">=", "ge"), Gt: (">", "gt"), Le: ("<=", "le"), Lt: ("<", "lt")}[type(c)]
            words.append(f"{sign} {getattr(c, bound)}")
    return " ".join(words)


def _shown(value: Any) -> str:
    """A value as the message quotes it: YAML's words for null and booleans, else its repr, shortened."""
    text = "null" if value is None else str(value).lower() if isinstance(value, bool) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_MISSING = object()


def _lines(err: ValidationError, params: Mapping[str, Any], schema: type[BaseModel]) -> list[str]:
    """One line per key that pydantic's errors are about (a union's or a list's several errors are one key's)."""
    lines: dict[str, str] = {}
    for error in err.errors():
        section, where, value, field, part = schema, [], params, None, None
        for part in error["loc"]:
            fields = {f.alias or n: f for n, f in section.model_fields.items()} if section is not None else None
            if fields is None:
                break  # inside a key's value: a list item, a union's member
            if part not in fields:  # a key the section does not take
                field = None
                where.append(str(part))
                break
            field, where = fields[part], [*where, str(part)]
            value = value.get(part, _MISSING) if isinstance(value, Mapping) else _MISSING
            inner = field.annotation
            section = inner if isinstance(inner, type) and issubclass(inner, BaseModel) else None
        key = ".".join(where)
        if key in lines:
            continue
        if field is None:
            owner = ".".join(where[:-1])
            taken = ", ".join(f.alias or n for n, f in section.model_fields.items())
            lines[key] = f"{key}: unknown key; {_title(owner, params)} takes {taken}"
        elif error["type"] == "missing":
            lines[key] = f"{key}: missing ({describe(field.annotation, field.metadata)})"
        elif section is not None and error["loc"][-1] == part:  # the section itself is no mapping
            lines[key] = f"{key}: expected {describe(section)}, got {_shown(value)}"
        else:
            lines[key] = f"{key}: expected {describe(field.annotation, field.metadata)}, got {_shown(value)}"
    return list(lines.values())


def _title(owner: str, params: Mapping[str, Any]) -> str:
    """A section as a message names it: a model's with its architecture (``DAE_B (architecture dae)``)."""
    architecture = _declared(params)[0].get(owner)
    return f"{owner} (architecture {architecture})" if architecture else owner


def _declared(params: Mapping[str, Any]) -> tuple[dict[str, str], list[str]]:
    """The declared models, ``{NAME: architecture}``, of those declared well, and the problems of ``models``."""
    section, found, problems = params.get("models"), {}, []
    where: dict[str, str] = {}
    if not isinstance(section, Mapping):
        wanted = f"{' and '.join(ENCODINGS)}, each a mapping of NAME: architecture"
        return {}, [f"models: missing ({wanted})" if section is None else
                    f"models: expected {wanted}, got {_shown(section)}"]
    for encoding, declared in section.items():
        if encoding not in ENCODINGS:
            problems.append(f"models.{encoding}: unknown key; models takes {', '.join(ENCODINGS)}")
            continue
        if declared is not None and not isinstance(declared, Mapping):
            problems.append(f"models.{encoding}: expected a mapping of NAME: architecture, got {_shown(declared)}")
            continue
        for name, architecture in (declared or {}).items():
            key = f"models.{encoding}.{name}"
            if not isinstance(name, str) or not name.isidentifier():
                problems.append(f"{key}: expected a model name (letters, digits and _, not first), got {_shown(name)}")
            elif name in SECTIONS or name == "models":
                problems.append(f"{key}: a model cannot be named as the params section {name}")
            elif name in where:
                problems.append(f"{key}: declared twice (also under models.{where[name]})")
            elif not isinstance(architecture, str) or not _architecture(architecture):
                problems.append(f"{key}: expected an architecture, forcelang/models/<architecture>.py defining MODEL"
                                f", got {_shown(architecture)}")
            else:
                where[name] = encoding
                if name not in params:
                    problems.append(f"{name}: missing (models.{encoding} declares {name}: {architecture}; its section "
                                    f"holds every hyperparameter of {architecture})")
                else:
                    found[name] = architecture
    return found, problems


def _architecture(name: str) -> bool:
    try:
        hyperparameters(name)
    except ValueError:
        return False
    return True


def _across(params: Mapping[str, Any]) -> list[str]:
    """What holds between keys (each key's own type checked already)."""
    problems = []
    translate, steps = params["translate"], params["preprocess"]["steps"]
    window, order = translate["savgol_window"], translate["savgol_order"]
    if translate["differentiator"] == "savgol" and (window % 2 == 0 or not order < window <= steps + 1):
        problems.append(f"translate.savgol_window: expected an odd integer above translate.savgol_order ({order}) "
                        f"and at most preprocess.steps + 1 ({steps + 1}), got {window}")
    if translate["differentiator"] == "difference" and translate["smooth"] % 2 == 0:
        problems.append(f"translate.smooth: expected an odd integer (a centred window), got {translate['smooth']}")
    return problems


def _laid_over(base: Mapping[str, Any], overlay: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in overlay.items():
        merged[key] = (_laid_over(merged[key], value) if isinstance(value, Mapping)
                       and isinstance(merged.get(key), Mapping) else value)
    return merged

"""Text to MVV phrase as ``translate.method`` says: the one entry point of ``forcelang translate``, ``ForceLanguage``,
the served MLflow model and the round trip (docs/translation.md).

- ``compose`` (the default): :func:`forcelang.commands.parse`, the direction from the words that name axes and the
  modifier from the words that name magnitude or manner; it refuses what it cannot read safely.
- ``nearest_phrase``: docs/method.md §4, the paper's mapping: the MVV sentence of highest SBERT cosine when it
  exceeds ``translate.sigma``, else the empty phrase; it never refuses, and its confidence is that cosine (0 when
  negative).

Settings without ``translate.method`` (a model logged before the key existed) map with ``nearest_phrase``, the
mapping such a model was made with.
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from forcelang.commands import Reading, parse_many
from forcelang.vocab import Phrase

if TYPE_CHECKING:
    from sentence_transformers import SentenceTransformer

    from forcelang.phrases import PhraseTable

METHODS: tuple[str, ...] = ("compose", "nearest_phrase")
DEFAULT_METHOD = "compose"
UNRECORDED_METHOD = "nearest_phrase"


def method_of(translate: Mapping[str, Any]) -> str:
    """``translate.method`` of a params ``translate`` section, checked."""
    method = str(translate.get("method", UNRECORDED_METHOD))
    if method not in METHODS:
        raise ValueError(f"translate.method must be one of {', '.join(METHODS)}, got {method!r}")
    return method


def needs_encoder(translate: Mapping[str, Any]) -> bool:
    return method_of(translate) == "nearest_phrase"


def map_texts(texts: Sequence[str], translate: Mapping[str, Any], *,
              encoder: Callable[[], "SentenceTransformer"] | None = None,
              table: Callable[[], "PhraseTable"] | None = None) -> list[Reading]:
    """The :class:`~forcelang.commands.Reading` of each text under ``translate`` (the params' section).

    ``encoder`` and ``table`` give the SBERT encoder and the MVV phrase table when ``nearest_phrase`` needs them
    (called only then, so ``compose`` never loads an encoder)."""
    if method_of(translate) == "compose":
        return parse_many(texts)
    from forcelang.phrases import open_vocabulary

    if encoder is None or table is None:
        raise ValueError("translate.method nearest_phrase needs an SBERT encoder and the MVV phrase table")
    mapped = open_vocabulary(list(texts), encoder=encoder(), table=table(), sigma=float(translate["sigma"]))
    return [Reading(phrase, min(max(similarity, 0.0), 1.0)) for phrase, similarity in mapped]


def mapper(params: Mapping[str, Any]) -> Callable[[Sequence[str]], list[Reading]]:
    """:func:`map_texts` under ``params["translate"]``, with the encoder ``embed.sbert_model`` names and the MVV
    table rendered with ``translate.direction_join``, each loaded once and only when ``nearest_phrase`` needs it."""
    from forcelang import sbert
    from forcelang.phrases import PhraseTable

    translate = params["translate"]
    encoder = cache(lambda: sbert.load_encoder(str(params["embed"]["sbert_model"])))
    table = cache(lambda: PhraseTable.encode(encoder(), join=str(translate["direction_join"])))
    return lambda texts: map_texts(texts, translate, encoder=encoder, table=table)


def phrase_reader(params: Mapping[str, Any]) -> Callable[[Sequence[str]], list[Phrase]]:
    """:func:`mapper` for texts that must be read (the round trip's MVV phrase texts): their phrases, and a
    ``ValueError`` naming the first text refused."""
    read = mapper(params)

    def phrases(texts: Sequence[str]) -> list[Phrase]:
        readings = read(texts)
        for text, reading in zip(texts, readings):
            if reading.refusal is not None:
                raise ValueError(f"text mapping ({method_of(params['translate'])}) refuses {text!r}: {reading.refusal}")
        return [reading.phrase for reading in readings]

    return phrases

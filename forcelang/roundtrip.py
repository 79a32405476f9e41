"""Cycle consistency of the trained translators: phrase -> force by one model, force -> phrase by another.

Where it sits: after the ``train_{b,s}@MODEL`` stages. ``python -m stages.roundtrip`` loads
``<paths.models>/<MODEL>/`` for each declared model (``params.yaml``'s ``models``), maps the text of every MVV phrase
(docs/method.md §1: 13 x 18 + the empty phrase, rendered with ``translate.direction_join``) to a phrase with
``translate.method`` (:mod:`forcelang.mapping`, as ``forcelang translate`` does), translates it to an impulse
profile with each model (the *translator*), describes each profile back with each model (the *describer*, the
translator itself included) and writes ``paths.roundtrip``: one row per (translator, describer) with the number of
phrases and the share whose modifier, direction, and both come back. The report stage shows it as a table.

This is what a user of ``forcelang translate`` then ``forcelang describe`` gets: a force curve that the models
themselves read as the phrase it came from. Profiles pass between models in the training units (both models were
fitted on the same ``profiles.npz``), so no scaling is involved.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from forcelang import vocab
from forcelang.models.base import Translator
from forcelang.vocab import Phrase

COLUMNS = ["translator", "describer", "phrases", "modifier_back", "direction_back", "phrase_back"]


def cycle_table(models: Mapping[str, Translator], phrases: Sequence[Phrase] = vocab.MVV_PHRASES, *,
                read: Callable[[Sequence[str]], list[Phrase]] | None = None, join: str = "and") -> pd.DataFrame:
    """Shares of ``phrases`` that come back through each (translator, describer) pair of ``models``; with ``read``
    (:func:`forcelang.mapping.phrase_reader`) the translators get what it reads in each phrase's text
    (:func:`forcelang.vocab.phrase_text` with ``join``)."""
    phrases = [tuple(p) for p in phrases]
    asked = phrases if read is None else read([vocab.phrase_text(*p, join) for p in phrases])
    true_mod = np.array([m for m, _ in phrases])
    true_dir = np.array([d for _, d in phrases])
    rows = []
    for t_name, translator in models.items():
        impulse = np.asarray(translator.phrase_to_force(asked), dtype=np.float32)
        for d_name, describer in models.items():
            back = describer.force_to_phrase(impulse)
            mod_ok = np.array([m for m, _ in back]) == true_mod
            dir_ok = np.array([d for _, d in back]) == true_dir
            rows.append((t_name, d_name, len(phrases), mod_ok.mean(), dir_ok.mean(), (mod_ok & dir_ok).mean()))
    return pd.DataFrame(rows, columns=COLUMNS)


def markdown(table: pd.DataFrame, column: str = "phrase_back") -> str:
    """A translator x describer matrix of one share, as a markdown table (rows: translator)."""
    wide = table.pivot(index="translator", columns="describer", values=column)
    order = list(dict.fromkeys(table["translator"]))
    wide = wide.loc[order, order]
    lines = ["| phrase -> force by \\ force -> phrase by | " + " | ".join(order) + " |",
             "| --- | " + " | ".join("---" for _ in order) + " |"]
    for name, row in wide.iterrows():
        lines.append(f"| {name} | " + " | ".join(f"**{v:.2f}**" if name == d else f"{v:.2f}"
                                                  for d, v in row.items()) + " |")
    return "\n".join(lines)

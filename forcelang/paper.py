"""The paper's published results beside a run's: the 75 heatmap values, cell by cell, and its ordering claims.

Where it sits: inside ``report``. ``paths.published`` (``data/published/paper.csv``: setting, model, metric, value)
holds the values of the paper's three heatmaps; :func:`against_published` lines each one up with this run's mean and
95% interval, and :func:`claims` checks each ordering the paper's results section states ("every neural model ahead
of SVM_KNN on FPAcc", ...) against the run's intervals. A claim is *clear* when the two intervals do not overlap.

The claims name the paper's five models (``forcelang.faithful.AUTHORS_MODELS``), not ``params.yaml``'s ``models``:
a setting whose run lacks one of them is left out of the claims.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import pandas as pd

from forcelang.faithful import AUTHORS_MODELS
from forcelang.metrics import LOWER_IS_BETTER, METRICS
from forcelang.models import declared

PUBLISHED_COLUMNS = ("setting", "model", "metric", "value")

PAPER_ENCODER = "all-mpnet-base-v2"
BASELINE, *NEURAL = AUTHORS_MODELS  # SVM_KNN; DMLP_B, DMLP_S, DAE_B, DAE_S
BINARY, SBERT = ["DMLP_B", "DAE_B"], ["DMLP_S", "DAE_S"]


def load_published(path: str | os.PathLike) -> pd.DataFrame:
    """The published values (``PUBLISHED_COLUMNS``); ``ValueError`` naming the file for another layout."""
    table = pd.read_csv(path)
    if tuple(table.columns) != PUBLISHED_COLUMNS:
        raise ValueError(f"{path}: expected the columns {','.join(PUBLISHED_COLUMNS)}, found {','.join(table.columns)}")
    return table


def against_published(summary: Mapping[str, Any], published: pd.DataFrame) -> pd.DataFrame:
    """One row per published (setting, model, metric) that this run has: the paper's value, the run's mean and
    interval, and ``inside``: whether the published value lies within the run's 95% interval."""
    rows = []
    for cell in published.itertuples(index=False):
        stats = summary.get(cell.setting, {}).get(cell.model, {}).get(cell.metric)
        if stats is None:
            continue
        lo, hi = stats["ci95"]
        rows.append({"setting": cell.setting, "model": cell.model, "metric": cell.metric, "paper": cell.value,
                     "mean": stats["mean"], "lo": lo, "hi": hi, "inside": bool(lo <= cell.value <= hi)})
    return pd.DataFrame(rows, columns=["setting", "model", "metric", "paper", "mean", "lo", "hi", "inside"])


def published_table(cells: pd.DataFrame, setting: str) -> list[str]:
    """Markdown lines: the setting's cells in model, metric order, ``outside`` marked in bold."""
    sub = cells[cells.setting == setting]
    if sub.empty:
        return []
    lines = [f"{int(sub.inside.sum())} of {len(sub)} published values lie inside this run's 95% interval.", "",
             "| model | metric | paper | this run [95% interval] | paper's value |", "| --- | --- | --- | --- | --- |"]
    for row in sub.itertuples(index=False):
        mark = "inside" if row.inside else "**outside**"
        lines.append(f"| {row.model} | {row.metric} | {row.paper:.3f} | {row.mean:.3f} [{row.lo:.3f}, {row.hi:.3f}] "
                     f"| {mark} |")
    return lines + [""]


def published_grid(published: pd.DataFrame, setting: str) -> pd.DataFrame:
    """Metrics x models of the paper's values for ``setting`` (the heatmap layout); empty when none is published."""
    sub = published[published.setting == setting]
    return sub.pivot(index="metric", columns="model", values="value").reindex(index=list(METRICS))


# ---------------------------------------------------------------- the ordering claims of the paper's results
def better(summary: Mapping[str, Any], setting: str, metric: str, a: str, b: str) -> tuple[bool, bool]:
    """(a's mean is better than b's, and clearly: the intervals do not overlap)."""
    x, y = summary[setting][a][metric], summary[setting][b][metric]
    if metric in LOWER_IS_BETTER:
        return x["mean"] < y["mean"], x["ci95"][1] < y["ci95"][0]
    return x["mean"] > y["mean"], x["ci95"][0] > y["ci95"][1]


def verdict(pairs: list[tuple[bool, bool]]) -> str:
    held = sum(ok for ok, _ in pairs)
    clear = sum(c for _, c in pairs)
    if held == len(pairs):
        return f"**holds** ({clear} of {len(pairs)} comparisons clear)"
    return f"does not hold: {held} of {len(pairs)} comparisons in the claimed order ({clear} clear)"


def _cell(summary: Mapping[str, Any], setting: str, model: str, metric: str) -> str:
    s = summary[setting][model][metric]
    return f"{model} {s['mean']:.3f} [{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]"


def claims(summary: Mapping[str, Any]) -> list[tuple[str, str, str]]:
    """(the claim, its verdict here, the numbers behind it) for each claim whose setting has all five models."""
    have = {s for s, by_model in summary.items() if set(AUTHORS_MODELS) <= set(by_model)}
    rows = []
    for setting in ("in_distribution", "ood_modifier", "ood_direction"):
        if setting in have:
            pairs = [better(summary, setting, "FPAcc", m, BASELINE) for m in NEURAL]
            rows.append((f"{setting}: every neural model ahead of {BASELINE} on FPAcc", verdict(pairs),
                         "; ".join(_cell(summary, setting, m, "FPAcc") for m in AUTHORS_MODELS)))
    s = "in_distribution"
    if s in have:
        pairs = [better(summary, s, metric, f"DAE_{e}", f"DMLP_{e}") for e in "BS" for metric in METRICS]
        rows.append(("in_distribution: DAE ahead of DMLP on every metric (B and S)", verdict(pairs),
                     f"{sum(ok for ok, _ in pairs)} of {len(pairs)} (model pair, metric) cells"))
        for metric, paper in (("ModSim", 0.58), ("PhraseSim", 0.78)):
            pairs = [better(summary, s, metric, "DAE_B", m) for m in AUTHORS_MODELS if m != "DAE_B"]
            best = max(AUTHORS_MODELS, key=lambda m: summary[s][m][metric]["mean"])
            rows.append((f"in_distribution: DAE_B has the best {metric} (paper: {paper})", verdict(pairs),
                         f"best: {_cell(summary, s, best, metric)}; {_cell(summary, s, 'DAE_B', metric)}"))
        pairs = [better(summary, s, metric, b, sb) for b, sb in zip(BINARY, SBERT) for metric in METRICS]
        rows.append(("in_distribution: binary ahead of SBERT (DMLP_B > DMLP_S, DAE_B > DAE_S)", verdict(pairs),
                     f"{sum(ok for ok, _ in pairs)} of {len(pairs)} (pair, metric) cells"))
    s = "ood_modifier"
    if s in have:
        for model, metric, paper in (("DAE_S", "FPAcc", 5.41), ("DAE_B", "PhraseSim", 0.68)):
            pairs = [better(summary, s, metric, model, m) for m in AUTHORS_MODELS if m != model]
            pick = min if metric in LOWER_IS_BETTER else max
            best = pick(AUTHORS_MODELS, key=lambda m: summary[s][m][metric]["mean"])
            rows.append((f"ood_modifier: {model} has the best {metric} (paper: {paper})", verdict(pairs),
                         f"best: {_cell(summary, s, best, metric)}"))
    s = "ood_direction"
    if s in have:
        for metrics_, first, second, label in ((["FPAcc", "FDAcc"], SBERT, BINARY, "SBERT ahead of binary"),
                                                (["ModSim", "DirSim", "PhraseSim"], BINARY, SBERT,
                                                 "binary ahead of SBERT")):
            pairs = [better(summary, s, metric, a, b) for metric in metrics_ for a in first for b in second]
            rows.append((f"ood_direction: {label} on {', '.join(metrics_)}", verdict(pairs),
                         "; ".join(_cell(summary, s, m, metrics_[-1]) for m in [*first, *second])))
    return rows


def claims_table(summary: Mapping[str, Any]) -> list[str]:
    """The claims as markdown lines (empty when no setting has all five models)."""
    rows = claims(summary)
    if not rows:
        return []
    return ["| the paper says | this run | numbers (mean [95% interval]) |", "| --- | --- | --- |",
            *(f"| {a} | {b} | {c} |" for a, b, c in rows), ""]


# ---------------------------------------------------------------- the paper's protocol
def protocol_departures(params: Mapping[str, Any]) -> list[str]:
    """How a run's protocol is smaller than the paper's, in words ("3 seeds", "2 held-out modifiers", "64 epochs"):
    fewer in-distribution seeds than 30, a list of held-out words instead of ``all``, fewer epochs than 1024 for a
    neural model, another sentence encoder than the paper's. Empty for the paper's protocol."""
    ev, out = params["eval"], []
    settings = ev["settings"]
    if "in_distribution" in settings and ev["in_distribution"]["seeds"] < 30:
        out.append(f"{ev['in_distribution']['seeds']} in-distribution seeds (the paper: 30)")
    for setting, noun in (("ood_modifier", "modifiers"), ("ood_direction", "directions")):
        words = ev[setting]["words"]
        if setting in settings and words != "all":
            out.append(f"{len(words)} held-out {noun} (the paper: all)")
    epochs = sorted({params[m]["epochs"] for m in declared(params) if "epochs" in params[m]})
    if epochs and epochs != [1024]:
        out.append(f"{'/'.join(map(str, epochs))} epochs (the paper: 1024)")
    encoders = {str(params[section]["sbert_model"]).removeprefix("sentence-transformers/")
                for section in ("embed", "metrics")}
    if encoders != {PAPER_ENCODER}:
        out.append(f"the {' and '.join(sorted(encoders))} encoder (the paper: {PAPER_ENCODER})")
    return out

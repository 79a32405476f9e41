"""The paper's ordering claims (its §Results), checked against a ``reports/metrics.json`` with its 95% intervals.

    python bench/paper_claims.py reports/metrics.json [--out claims.md]

Each claim is an ordering of model means; the verdict says whether the means follow it and whether every
comparison is *clear* (the two 95% intervals do not overlap). The claims name the paper's five models (the authors'
code's, ``forcelang.faithful.AUTHORS_MODELS``), not ``params.yaml``'s ``models``; the metrics file must hold all five.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Optional

import typer

from forcelang.faithful import AUTHORS_MODELS
from forcelang.metrics import METRICS

# The paper's models, as its claims group them (not params.yaml's `models`: the claims are about these five).
BASELINE, *NEURAL = AUTHORS_MODELS  # SVM_KNN; DMLP_B, DMLP_S, DAE_B, DAE_S
BINARY, SBERT = ["DMLP_B", "DAE_B"], ["DMLP_S", "DAE_S"]


def better(summary: Mapping[str, Any], setting: str, metric: str, a: str, b: str) -> tuple[bool, bool]:
    """(a's mean is better than b's, and clearly: the intervals do not overlap)."""
    x, y = summary[setting][a][metric], summary[setting][b][metric]
    if metric == "FPAcc":
        return x["mean"] < y["mean"], x["ci95"][1] < y["ci95"][0]
    return x["mean"] > y["mean"], x["ci95"][0] > y["ci95"][1]


def verdict(pairs: list[tuple[bool, bool]]) -> str:
    held = sum(ok for ok, _ in pairs)
    clear = sum(c for _, c in pairs)
    if held == len(pairs):
        return f"**holds** ({clear} of {len(pairs)} comparisons clear)"
    return f"does not hold: {held} of {len(pairs)} comparisons in the claimed order ({clear} clear)"


def cell(summary, setting, model, metric) -> str:
    s = summary[setting][model][metric]
    return f"{model} {s['mean']:.3f} [{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]"


def claims(summary: Mapping[str, Any]) -> list[tuple[str, str, str]]:
    rows = []
    for setting in ("in_distribution", "ood_modifier", "ood_direction"):
        if setting not in summary:
            continue
        pairs = [better(summary, setting, "FPAcc", m, BASELINE) for m in NEURAL]
        rows.append((f"{setting}: every neural model ahead of {BASELINE} on FPAcc", verdict(pairs),
                     "; ".join(cell(summary, setting, m, "FPAcc") for m in AUTHORS_MODELS)))
    s = "in_distribution"
    if s in summary:
        pairs = [better(summary, s, metric, f"DAE_{e}", f"DMLP_{e}") for e in "BS" for metric in METRICS]
        rows.append(("in_distribution: DAE ahead of DMLP on every metric (B and S)", verdict(pairs),
                     f"{sum(ok for ok, _ in pairs)} of {len(pairs)} (model pair, metric) cells"))
        for metric, paper in (("ModSim", 0.58), ("PhraseSim", 0.78)):
            pairs = [better(summary, s, metric, "DAE_B", m) for m in AUTHORS_MODELS if m != "DAE_B"]
            best = max(summary[s], key=lambda m: summary[s][m][metric]["mean"])
            rows.append((f"in_distribution: DAE_B has the best {metric} (paper: {paper})", verdict(pairs),
                         f"best: {cell(summary, s, best, metric)}; {cell(summary, s, 'DAE_B', metric)}"))
        pairs = [better(summary, s, metric, b, sb) for b, sb in zip(BINARY, SBERT) for metric in METRICS]
        rows.append(("in_distribution: binary ahead of SBERT (DMLP_B > DMLP_S, DAE_B > DAE_S)", verdict(pairs),
                     f"{sum(ok for ok, _ in pairs)} of {len(pairs)} (pair, metric) cells"))
    s = "ood_modifier"
    if s in summary:
        for model, metric, paper in (("DAE_S", "FPAcc", 5.41), ("DAE_B", "PhraseSim", 0.68)):
            others = [m for m in summary[s] if m != model]
            pairs = [better(summary, s, metric, model, m) for m in others]
            best = (min if metric == "FPAcc" else max)(summary[s], key=lambda m: summary[s][m][metric]["mean"])
            rows.append((f"ood_modifier: {model} has the best {metric} (paper: {paper})", verdict(pairs),
                         f"best: {cell(summary, s, best, metric)}"))
    s = "ood_direction"
    if s in summary:
        for metrics_, first, second, label in ((["FPAcc", "FDAcc"], SBERT, BINARY, "SBERT ahead of binary"),
                                                (["ModSim", "DirSim", "PhraseSim"], BINARY, SBERT,
                                                 "binary ahead of SBERT")):
            pairs = [better(summary, s, metric, a, b) for metric in metrics_ for a in first for b in second]
            rows.append((f"ood_direction: {label} on {', '.join(metrics_)}", verdict(pairs),
                         "; ".join(cell(summary, s, m, metrics_[-1]) for m in [*first, *second])))
    return rows


def main(
    metrics: Path = typer.Argument(..., help="a reports/metrics.json"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the markdown table here"),
) -> None:
    rows = claims(json.loads(metrics.read_text()))
    text = "\n".join(["| the paper says | here | numbers (mean [95% interval]) |", "| --- | --- | --- |",
                      *(f"| {a} | {b} | {c} |" for a, b, c in rows)]) + "\n"
    print(text)
    if out:
        out.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    typer.run(main)

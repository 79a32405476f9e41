"""A model beyond the paper against the best of the paper's five in every cell, and its ablation, both paired on the
same splits (docs/results-digitized/beyond-the-paper.md).

``table``: for each (setting, metric), the best of the paper's five models in the run (lowest FPAcc, highest of
the others: the mean over the splits), the candidate's mean, the paired difference candidate - best with its
Student-t 95% interval over the splits both ran, whether the candidate's mean is the better one, and the best of
the paper's published values for the cell beside the candidate's distance from it:

    python -m bench.beyond_paper table reports/eval --model AXIS_X --out table.md
    python -m bench.beyond_paper table reports/eval --model AXIS_X --reference docs/results-digitized/metrics.json

``--reference``: the best of the five per cell is taken from that run's means (a full run of the five), and paired
with this run's splits of that model where they were evaluated here (a row says when they were not).

``ablation``: the candidate's per-split means in several DVC experiments (read from each experiment's commit with
``dvc.api``), each against a base experiment: one row per experiment, each cell its mean and the paired
difference from the base:

    python -m bench.beyond_paper ablation axis-base axis-axes axis-mbr beyond --model AXIS_X --out ablation.md

An evaluation folder is ``paths.eval`` (``<setting>/<MODEL>/splits.parquet`` per evaluated pair).
"""

from __future__ import annotations

import gc
from pathlib import Path
from typing import List, Optional

import numpy as np
import pandas as pd
import typer

from forcelang import io
from forcelang.faithful import AUTHORS_MODELS
from forcelang.metrics import LOWER_IS_BETTER, METRICS
from forcelang.report import mean_ci95

app = typer.Typer(add_completion=False)
SETTINGS = ("in_distribution", "ood_modifier", "ood_direction", "loso")


def read_eval(folder: Path) -> pd.DataFrame:
    """Every ``<setting>/<MODEL>/splits.parquet`` below ``folder``, as one long table."""
    files = sorted(folder.glob("*/*/splits.parquet"))
    if not files:
        raise SystemExit(f"{folder}: no <setting>/<MODEL>/splits.parquet (expected an evaluation folder, paths.eval)")
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)


def read_experiment(rev: str, model: str, settings: List[str], eval_dir: str) -> pd.DataFrame:
    """``model``'s per-split means in every setting of ``settings`` that experiment (or git revision) ``rev``
    evaluated, read from its commit and the DVC cache."""
    import dvc.api
    from dvc.exceptions import PathMissingError

    tables = []
    for setting in settings:
        path = f"{eval_dir}/{setting}/{model}/splits.parquet"
        try:
            with dvc.api.open(path, rev=rev, mode="rb") as f:
                tables.append(pd.read_parquet(f))
        except (FileNotFoundError, PathMissingError):  # a setting that experiment did not evaluate
            continue
    gc.collect()  # dvc.api's git objects close now, not in a noisy __del__ at interpreter shutdown
    if not tables:
        raise SystemExit(f"{rev}: no {eval_dir}/<setting>/{model}/splits.parquet in that experiment")
    return pd.concat(tables, ignore_index=True)


def better(metric: str, a: float, b: float) -> bool:
    """Whether ``a`` is better than ``b`` on ``metric``."""
    return a < b if metric in LOWER_IS_BETTER else a > b


def paired(a: pd.DataFrame, b: pd.DataFrame) -> tuple[int, float, float, float]:
    """Splits in common, then the mean of b - a over them with its 95% interval (``a``, ``b``: split -> value)."""
    both = a.merge(b, on="split", suffixes=("_a", "_b"))
    diff, lo, hi = mean_ci95((both["value_b"] - both["value_a"]).to_numpy())
    return len(both), diff, lo, hi


def against_best(results: pd.DataFrame, model: str, published: pd.DataFrame | None,
                 reference: dict | None = None) -> pd.DataFrame:
    """One row per (setting, metric) where ``model`` was evaluated. The best of the paper's five is the best mean
    in ``results``, or in ``reference`` (a ``metrics.json`` of a run of the five) when given; when that model's
    splits are not in ``results`` the row carries the reference's mean and no paired difference."""
    rows = []
    settings = [s for s in SETTINGS if s in set(results["setting"])]
    for setting in settings:
        for metric in METRICS:
            cell = results[(results["setting"] == setting) & (results["metric"] == metric)]
            means = cell.groupby("model")["value"].mean()
            pick = lambda name: cell[cell["model"] == name][["split", "value"]]
            if reference is not None and setting in reference:
                faithful = pd.Series({m: v[metric]["mean"] for m, v in reference[setting].items()
                                      if m in AUTHORS_MODELS})
            else:
                faithful = means[[m for m in AUTHORS_MODELS if m in means.index]]
            if model not in means.index or faithful.empty:
                continue
            best = faithful.idxmin() if metric in LOWER_IS_BETTER else faithful.idxmax()
            rerun = best in means.index
            splits, diff, lo, hi = paired(pick(best), pick(model)) if rerun else (0, np.nan, np.nan, np.nan)
            best_mean = means[best] if rerun else float(faithful[best])
            row = {"setting": setting, "metric": metric, "splits": splits or cell[cell["model"] == model].shape[0],
                   "best": best, "best_mean": best_mean,
                   "best_sd": pick(best)["value"].std(ddof=1) if rerun else np.nan,
                   "mean": means[model], "sd": pick(model)["value"].std(ddof=1),
                   "diff": diff, "lo": lo, "hi": hi, "better": better(metric, means[model], best_mean),
                   "paired": rerun, "paper_model": None, "paper": np.nan}
            if published is not None:
                paper = published[(published["setting"] == setting) & (published["metric"] == metric)]
                if not paper.empty:
                    top = paper.loc[paper["value"].idxmin() if metric in LOWER_IS_BETTER else paper["value"].idxmax()]
                    row.update(paper_model=top["model"], paper=float(top["value"]))
            rows.append(row)
    if not rows:
        raise SystemExit(f"no cell holds both {model} and one of the paper's five models")
    return pd.DataFrame(rows)


def table_markdown(table: pd.DataFrame, model: str) -> str:
    lines = []
    for setting, g in table.groupby("setting", sort=False):
        n = int(g.loc[g["paired"], "splits"].max()) if g["paired"].any() else int(g["splits"].iloc[0])
        lines += [f"### {setting} ({n} splits)", "",
                  f"| metric | best of the five | {model} | {model} - best [paired 95%] | {model} better | "
                  f"paper's best published | {model} - paper |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in g.itertuples():
            paper = (f"{r.paper:.3f} ({r.paper_model}) | {r.mean - r.paper:+.3f}" if isinstance(r.paper_model, str)
                     else "- | -")
            best = (f"{r.best_mean:.3f} ± {r.best_sd:.3f} ({r.best})" if r.paired
                    else f"{r.best_mean:.3f} ({r.best}, reference run)")
            diff = (f"{r.diff:+.3f} [{r.lo:+.3f}, {r.hi:+.3f}]" if r.paired
                    else f"{r.mean - r.best_mean:+.3f} (not paired: {r.best} not rerun)")
            lines.append(f"| {r.metric} | {best} | {r.mean:.3f} ± {r.sd:.3f} | {diff} | "
                         f"{'**yes**' if r.better else 'no'} | {paper} |")
        lines.append("")
    return "\n".join(lines)


@app.command()
def table(
    eval_dir: Path = typer.Argument(..., help="an evaluation folder (paths.eval: <setting>/<MODEL>/splits.parquet)"),
    model: str = typer.Option(..., "--model", help="the candidate model"),
    published: Optional[Path] = typer.Option(Path("data/published/paper.csv"), "--published",
                                             help="the paper's published values (setting, model, metric, value)"),
    reference: Optional[Path] = typer.Option(None, "--reference",
                                             help="a metrics.json of a run of the five: which is best per cell"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the markdown tables here"),
) -> None:
    """The candidate against the best of the paper's five in every cell."""
    paper = pd.read_csv(published) if published is not None and published.is_file() else None
    ref = io.read_json(reference) if reference is not None else None
    result = against_best(read_eval(eval_dir), model, paper, ref)
    text = table_markdown(result, model)
    print(text)
    print(f"{model} better than the best of the five in {int(result['better'].sum())} of {len(result)} cells "
          f"({int(result['paired'].sum())} paired on the same splits)")
    if out:
        io.write_text(out, text)


@app.command()
def ablation(
    revs: List[str] = typer.Argument(..., help="DVC experiments (or git revisions): the base first"),
    model: str = typer.Option(..., "--model", help="the model whose evaluations are compared"),
    settings: List[str] = typer.Option(list(SETTINGS), "--setting", help="settings to read (repeatable)"),
    eval_dir: str = typer.Option("reports/eval", "--eval-dir", help="paths.eval in those experiments"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the markdown tables here"),
) -> None:
    """The model's means in each experiment, and the paired difference from the first (the base)."""
    runs = {rev: read_experiment(rev, model, settings, eval_dir) for rev in revs}
    base = runs[revs[0]]
    lines = []
    for setting in [s for s in settings if s in set(base["setting"])]:
        n = base[base["setting"] == setting]["split"].nunique()
        lines += [f"### {setting} ({n} splits)", "",
                  "| experiment | " + " | ".join(METRICS) + " |", "| --- |" + " --- |" * len(METRICS)]
        for rev, run in runs.items():
            cells = []
            for metric in METRICS:
                pick = lambda t: t[(t["setting"] == setting) & (t["metric"] == metric)][["split", "value"]]
                mine = pick(run)
                if mine.empty:
                    cells.append("-")
                    continue
                if rev == revs[0]:
                    cells.append(f"{mine['value'].mean():.3f}")
                    continue
                _, diff, lo, hi = paired(pick(base), mine)
                cells.append(f"{mine['value'].mean():.3f} ({diff:+.3f} [{lo:+.3f}, {hi:+.3f}])")
            lines.append(f"| {rev} | " + " | ".join(cells) + " |")
        lines.append("")
    text = "\n".join(lines)
    print(text)
    if out:
        io.write_text(out, text)


if __name__ == "__main__":
    app()

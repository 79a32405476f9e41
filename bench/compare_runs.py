"""Two runs of the protocol side by side, on the splits they share: per (setting, model, metric) each run's mean
with its spread over splits, the difference, its paired 95% interval, and whether it exceeds the spread.

Inputs are long tables of per-split means (``setting, split, model, metric, value``, CSV or parquet): a
``reports/results.parquet``, ``bench/side_by_side.py``'s ``results.csv``, or the authors' code's results in the
same layout. Used for the side-by-side with the authors' code and for the variants experiment:

    python bench/compare_runs.py AUTHORS.csv OURS.csv --labels "authors' code" "this project" --out table.md
    python bench/compare_runs.py faithful/results.parquet improvements/results.parquet --labels faithful variants

*spread*: the sample standard deviation over splits (seed to seed for in_distribution, held-out word to held-out
word for the ood settings); *beyond spread*: |difference| > the larger of the two spreads; *paired 95%*: the
Student-t interval of the per-split differences (B - A) on the same splits. Rows follow the settings' order in A and
the models' order of ``params.yaml``'s ``models`` (models it does not declare last).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Tuple

import pandas as pd
import typer

from forcelang import io
from forcelang.metrics import METRICS
from forcelang.models import declared
from forcelang.report import mean_ci95

KEYS = ["setting", "split", "model", "metric"]


def read(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)


def compare(a: pd.DataFrame, b: pd.DataFrame, models: Sequence[str]) -> pd.DataFrame:
    """One row per (setting, model, metric) the two tables share; ``models`` orders the rows."""
    both = a[KEYS + ["value"]].merge(b[KEYS + ["value"]], on=KEYS, suffixes=("_a", "_b"))
    if both.empty:
        raise SystemExit("no (setting, split, model, metric) in common between the two tables")
    rows = []
    for (setting, model, metric), g in both.groupby(["setting", "model", "metric"], sort=False):
        sd_a, sd_b = g["value_a"].std(ddof=1), g["value_b"].std(ddof=1)
        diff, lo, hi = mean_ci95((g["value_b"] - g["value_a"]).to_numpy())
        rows.append({"setting": setting, "model": model, "metric": metric, "splits": len(g),
                     "a": g["value_a"].mean(), "a_sd": sd_a, "b": g["value_b"].mean(), "b_sd": sd_b,
                     "diff": diff, "diff_lo": lo, "diff_hi": hi, "beyond_spread": abs(diff) > max(sd_a, sd_b)})
    out = pd.DataFrame(rows)
    order = {s: i for i, s in enumerate(dict.fromkeys(a["setting"]))}
    out["_s"] = out["setting"].map(order)
    out["_m"] = out["model"].map({m: i for i, m in enumerate(models)})
    out["_k"] = out["metric"].map({m: i for i, m in enumerate(METRICS)})
    return out.sort_values(["_s", "_m", "_k"]).drop(columns=["_s", "_m", "_k"]).reset_index(drop=True)


def markdown(table: pd.DataFrame, labels: tuple[str, str]) -> str:
    lines = []
    for setting, g in table.groupby("setting", sort=False):
        lines += [f"### {setting} ({int(g['splits'].iloc[0])} splits)", "",
                  f"| model | metric | {labels[0]} | {labels[1]} | difference [paired 95%] | beyond spread |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for r in g.itertuples():
            lines.append(f"| {r.model} | {r.metric} | {r.a:.3f} ± {r.a_sd:.3f} | {r.b:.3f} ± {r.b_sd:.3f} | "
                         f"{r.diff:+.3f} [{r.diff_lo:+.3f}, {r.diff_hi:+.3f}] | "
                         f"{'**yes**' if r.beyond_spread else 'no'} |")
        lines.append("")
    return "\n".join(lines)


def main(
    a: Path = typer.Argument(..., help="run A's per-split means (CSV or parquet)"),
    b: Path = typer.Argument(..., help="run B's per-split means (CSV or parquet)"),
    labels: Tuple[str, str] = typer.Option(("A", "B"), "--labels", help="column titles of A and B"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the markdown tables here"),
) -> None:
    table = compare(read(a), read(b), list(declared(io.load_params())))
    text = markdown(table, labels)
    print(text)
    print(f"cells beyond the spread: {int(table['beyond_spread'].sum())} of {len(table)}")
    if out:
        out.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    typer.run(main)

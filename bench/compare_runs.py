"""Two runs of the protocol side by side, on the splits they share: per (setting, model, metric) each run's mean
with its spread over splits, the difference, its paired 95% interval, and whether it exceeds the spread.

Inputs are long tables of per-split means (``setting, split, model, metric, value``, CSV or parquet): a
``reports/results.parquet``, ``bench/side_by_side.py``'s ``results.csv``, or the authors' code's results in the
same layout. Used for the side-by-side with the authors' code and for the variants experiment:

    python bench/compare_runs.py AUTHORS.csv OURS.csv --labels "authors' code" "this project" --out table.md
    python bench/compare_runs.py faithful/results.parquet improvements/results.parquet --labels faithful variants

*spread*: the sample standard deviation over splits (seed to seed for in_distribution, held-out word to held-out
word for the ood settings); *beyond spread*: |difference| > the larger of the two spreads; *paired 95%*: the
Student-t interval of the per-split differences (B - A) on the same splits.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from forcelang.metrics import METRICS
from forcelang.report import mean_ci95

MODELS = ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_S"]
KEYS = ["setting", "split", "model", "metric"]


def read(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)


def compare(a: pd.DataFrame, b: pd.DataFrame) -> pd.DataFrame:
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
    out["_m"] = out["model"].map({m: i for i, m in enumerate(MODELS)})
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    parser.add_argument("--labels", nargs=2, default=("A", "B"))
    parser.add_argument("--out", type=Path, help="write the markdown tables here")
    args = parser.parse_args()
    table = compare(read(args.a), read(args.b))
    text = markdown(table, tuple(args.labels))
    print(text)
    print(f"cells beyond the spread: {int(table['beyond_spread'].sum())} of {len(table)}")
    if args.out:
        args.out.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main()

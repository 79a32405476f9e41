"""Side by side: the authors' released code and this project's default, on the same trials and splits.

Reads two long tables of per-split means (``setting, split, model, metric, value``): the authors' code run outside
the project (see ``docs/results-digitized/side-by-side.md`` for how) and the project's ``evaluate_setting`` on the
same splits. Prints, and writes as markdown with ``--out``, one row per (setting, model, metric): each side's mean
over the splits with its spread (sample standard deviation over splits: seed to seed for in_distribution, word to
word for the ood settings), the difference of the means, and whether it exceeds the larger spread.

    python bench/compare_authors.py AUTHORS.csv OURS.csv --out docs/results-digitized/side-by-side-table.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from forcelang.metrics import METRICS

MODELS = ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_S"]


def compare(theirs: pd.DataFrame, ours: pd.DataFrame) -> pd.DataFrame:
    keys = ["setting", "split", "model", "metric"]
    both = theirs[keys + ["value"]].merge(ours[keys + ["value"]], on=keys, suffixes=("_theirs", "_ours"))
    if both.empty:
        raise SystemExit("no (setting, split, model, metric) in common between the two tables")
    both["paired"] = both["value_ours"] - both["value_theirs"]
    rows = []
    for (setting, model, metric), g in both.groupby(["setting", "model", "metric"], sort=False):
        sd_t, sd_o = g["value_theirs"].std(ddof=1), g["value_ours"].std(ddof=1)
        diff = g["value_ours"].mean() - g["value_theirs"].mean()
        rows.append({"setting": setting, "model": model, "metric": metric, "splits": len(g),
                     "theirs": g["value_theirs"].mean(), "theirs_sd": sd_t, "ours": g["value_ours"].mean(),
                     "ours_sd": sd_o, "diff": diff, "paired_sd": g["paired"].std(ddof=1),
                     "beyond_spread": abs(diff) > max(sd_t, sd_o)})
    out = pd.DataFrame(rows)
    out["model"] = pd.Categorical(out["model"], MODELS, ordered=True)
    out["metric"] = pd.Categorical(out["metric"], list(METRICS), ordered=True)
    order = {s: i for i, s in enumerate(dict.fromkeys(theirs["setting"]))}
    return out.sort_values(["setting", "model", "metric"], key=lambda c: c.map(order) if c.name == "setting" else c
                           ).reset_index(drop=True)


def markdown(table: pd.DataFrame) -> str:
    lines = []
    for setting, g in table.groupby("setting", sort=False):
        lines += [f"### {setting} ({int(g['splits'].iloc[0])} splits)", "",
                  "| model | metric | authors' code | this project | difference | paired sd | beyond spread |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in g.itertuples():
            lines.append(f"| {r.model} | {r.metric} | {r.theirs:.3f} ± {r.theirs_sd:.3f} | {r.ours:.3f} ± {r.ours_sd:.3f}"
                         f" | {r.diff:+.3f} | {r.paired_sd:.3f} | {'**yes**' if r.beyond_spread else 'no'} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("theirs", type=Path)
    parser.add_argument("ours", type=Path)
    parser.add_argument("--out", type=Path, help="write the markdown tables here")
    args = parser.parse_args()
    table = compare(pd.read_csv(args.theirs), pd.read_csv(args.ours))
    text = markdown(table)
    print(text)
    print(f"cells beyond the spread: {int(table['beyond_spread'].sum())} of {len(table)}")
    if args.out:
        args.out.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main()

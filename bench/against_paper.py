"""The report's "Against the paper" section for any ``metrics.json``: every published cell beside the run's, the
ordering claims, and a ``<setting>_vs_paper.png`` heatmap per published setting.

    python -m bench.against_paper docs/results-digitized/metrics.json --figures docs/results-digitized/figures \\
        --out docs/results-digitized/against-paper.md

The ``report`` stage writes the same section into ``reports/README.md`` for the run it reports; this script gives
it to a run made before, or elsewhere (its ``metrics.json`` is all it needs).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import pandas as pd
import typer

from forcelang import io, paper
from forcelang.metrics import METRICS
from forcelang.report import against_paper, paper_heatmap

PUBLISHED = Path(__file__).resolve().parents[1] / "data" / "published" / "paper.csv"


def main(
    metrics: Path = typer.Argument(..., exists=True, dir_okay=False, help="a run's metrics.json"),
    figures: Optional[Path] = typer.Option(None, "--figures", help="write <setting>_vs_paper.png here"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the markdown section here"),
    published: Path = typer.Option(PUBLISHED, "--published", help="the paper's values (setting,model,metric,value)"),
) -> None:
    summary = json.loads(metrics.read_text(encoding="utf-8"))
    table = paper.load_published(published)
    drawn = {}
    for setting, by_model in summary.items():
        grid = paper.published_grid(table, setting)
        if figures is None or grid.empty:
            continue
        ours = pd.DataFrame({m: [by_model[m][k]["mean"] for k in METRICS] for m in by_model}, index=list(METRICS))
        figures.mkdir(parents=True, exist_ok=True)
        paper_heatmap(ours, grid, figures / f"{setting}_vs_paper.png", title=setting)
        drawn[setting] = f"figures/{setting}_vs_paper.png"
    text = "\n".join(against_paper(summary, table, drawn, "data/published/paper.csv"))
    print(text)
    if out is not None:
        io.write_text(out, text)


if __name__ == "__main__":
    typer.run(main)

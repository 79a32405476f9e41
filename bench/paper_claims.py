"""The paper's ordering claims (its §Results), checked against a ``reports/metrics.json`` with its 95% intervals.

    python bench/paper_claims.py reports/metrics.json [--out claims.md]

The report stage prints the same table (``forcelang.paper.claims``); this runs it on any metrics file, e.g. an older
run's or one of ``docs/results-digitized/``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from forcelang.paper import claims_table


def main(
    metrics: Path = typer.Argument(..., help="a reports/metrics.json"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the markdown table here"),
) -> None:
    text = "\n".join(claims_table(json.loads(metrics.read_text())))
    print(text)
    if out:
        out.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    typer.run(main)

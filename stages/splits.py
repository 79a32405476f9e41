"""Stage ``splits@SETTING``: ``paths.index`` + ``eval.seed``, ``eval.SETTING`` -> ``<paths.splits>/SETTING.json``.

One file per setting, shared by every model's evaluation of that setting, so that changing one setting's params
(or adding a setting) reruns only that setting's evaluations. Content: ``{SETTING: [{"name", "held_out", "train",
"test"}]}`` (``forcelang.splits``).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import typer

from forcelang import io, tracking
from forcelang.splits import make_splits


def main(setting: str = typer.Argument(..., help="in_distribution, ood_modifier, ood_direction or loso")) -> None:
    params = io.load_params()
    ev, paths = params["eval"], params["paths"]
    with tracking.stage_run(f"splits@{setting}", params, keys=["eval.seed", f"eval.{setting}"]) as run:
        splits = make_splits(pd.read_parquet(paths["index"]), setting, seed=ev["seed"], options=ev[setting])
        io.write_json(Path(paths["splits"]) / f"{setting}.json", {setting: splits})
        run.log_metrics({f"splits.{setting}": len(splits)})


if __name__ == "__main__":
    typer.run(main)

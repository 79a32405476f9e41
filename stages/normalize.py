"""Stage ``normalize``: keep ``data.procedures`` and scale each participant's forces (docs/method.md §3).

In: ``paths.trials``. Out: ``paths.normalized`` (forces / scale) and ``paths.norm_stats``
(``participant,method,scale``, the numbers that map back to newtons).
"""

from __future__ import annotations

import pandas as pd
import typer

from forcelang import io
from forcelang.preprocess import normalize
from forcelang.tracking import stage_run


def main() -> None:
    params = io.load_params()
    paths = params["paths"]
    with stage_run("normalize", params, keys=["data", "preprocess"]) as run:
        table = pd.read_parquet(paths["trials"])
        normalized, stats = normalize(
            table, procedures=params["data"]["procedures"], method=params["preprocess"]["normalize"]
        )
        io.write_parquet(paths["normalized"], normalized)
        io.write_csv(paths["norm_stats"], stats)
        run.log_metrics(
            {
                "trials": len(normalized),
                "participants": len(stats),
                "scale_min": float(stats["scale"].min()),
                "scale_max": float(stats["scale"].max()),
            }
        )
        run.log_artifact(paths["norm_stats"])


if __name__ == "__main__":
    typer.run(main)

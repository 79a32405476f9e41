"""Stage ``normalize``: keep ``data.procedures`` and scale each participant's forces (SPEC §3).

In: ``data/interim/trials.parquet``. Out: ``data/interim/normalized.parquet`` (forces / scale) and
``data/interim/norm_stats.csv`` (``participant,method,scale``, the numbers that map back to newtons).
"""

from __future__ import annotations

import pandas as pd

from forcelang import io
from forcelang.preprocess import normalize
from forcelang.tracking import stage_run

TRIALS = "data/interim/trials.parquet"
NORMALIZED = "data/interim/normalized.parquet"
STATS = "data/interim/norm_stats.csv"


def main() -> None:
    params = io.load_params()
    with stage_run("normalize", params, keys=["data", "preprocess"]) as run:
        table = pd.read_parquet(TRIALS)
        normalized, stats = normalize(
            table, procedures=params["data"]["procedures"], method=params["preprocess"]["normalize"]
        )
        io.write_parquet(NORMALIZED, normalized)
        io.write_csv(STATS, stats)
        run.log_metrics(
            {
                "trials": len(normalized),
                "participants": len(stats),
                "scale_min": float(stats["scale"].min()),
                "scale_max": float(stats["scale"].max()),
            }
        )
        run.log_artifact(STATS)


if __name__ == "__main__":
    main()

"""Stage ``splits``: index.parquet + ``eval:`` params -> data/processed/splits.json (shared by every model)."""

from __future__ import annotations

import pandas as pd

from forcelang import io, tracking
from forcelang.splits import make_splits

INDEX = "data/processed/index.parquet"
OUT = "data/processed/splits.json"


def main() -> None:
    params = io.load_params()
    ev = params["eval"]
    with tracking.stage_run("splits", params, keys=["eval"]) as run:
        splits = make_splits(
            pd.read_parquet(INDEX),
            settings=ev["settings"],
            seed=ev["seed"],
            in_distribution=ev["in_distribution"],
            ood_modifier=ev.get("ood_modifier") or {},
            ood_direction=ev.get("ood_direction") or {},
            loso=ev.get("loso") or {},
        )
        io.write_json(OUT, splits)
        run.log_metrics({f"splits.{setting}": len(items) for setting, items in splits.items()})


if __name__ == "__main__":
    main()

"""Stage ``splits@SETTING``: index.parquet + ``eval.seed``, ``eval.SETTING`` -> data/processed/splits/SETTING.json.

One file per setting, shared by every model's evaluation of that setting, so that changing one setting's params
(or adding a setting) reruns only that setting's evaluations. Content: ``{SETTING: [{"name", "held_out", "train",
"test"}]}`` (``forcelang.splits``).
"""

from __future__ import annotations

import argparse

import pandas as pd

from forcelang import io, tracking
from forcelang.splits import make_splits

INDEX = "data/processed/index.parquet"


def out_path(setting: str) -> str:
    return f"data/processed/splits/{setting}.json"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m stages.splits", description=__doc__)
    parser.add_argument("setting")
    setting = parser.parse_args(argv).setting
    params = io.load_params()
    ev = params["eval"]
    with tracking.stage_run(f"splits@{setting}", params, keys=["eval.seed", f"eval.{setting}"]) as run:
        splits = make_splits(
            pd.read_parquet(INDEX),
            settings=[setting],
            seed=ev["seed"],
            in_distribution=ev.get("in_distribution") or {},
            ood_modifier=ev.get("ood_modifier") or {},
            ood_direction=ev.get("ood_direction") or {},
            loso=ev.get("loso") or {},
        )
        io.write_json(out_path(setting), splits)
        run.log_metrics({f"splits.{setting}": len(splits[setting])})


if __name__ == "__main__":
    main()

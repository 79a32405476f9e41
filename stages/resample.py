"""Stage ``resample``: trim / zero-end / resample every normalized trial and integrate it to an impulse profile.

In: ``data/interim/normalized.parquet``, ``data/interim/norm_stats.csv``. Out: ``data/processed/profiles.npz``
(``impulse``, ``force``, ``t``) and ``data/processed/index.parquet`` (one row per profile), SPEC §3.
"""

from __future__ import annotations

import pandas as pd

from forcelang import io
from forcelang.preprocess import profiles
from forcelang.tracking import stage_run

NORMALIZED = "data/interim/normalized.parquet"
STATS = "data/interim/norm_stats.csv"
PROFILES = "data/processed/profiles.npz"
INDEX = "data/processed/index.parquet"


def main() -> None:
    params = io.load_params()
    with stage_run("resample", params, keys=["preprocess"]) as run:
        table = pd.read_parquet(NORMALIZED)
        stats = pd.read_csv(STATS, dtype={"participant": str})
        settings = params["preprocess"]
        impulse, force, t, index = profiles(
            table, stats=stats, duration=float(settings["duration"]), steps=int(settings["steps"]),
            trim=str(settings["trim"]),
        )
        io.save_npz(PROFILES, impulse=impulse, force=force, t=t)
        io.write_parquet(INDEX, index)
        ends = table["t"].map(lambda samples: samples[-1])
        run.log_metrics({"profiles": len(index), "trimmed_trials": int((ends > t[-1]).sum())})


if __name__ == "__main__":
    main()

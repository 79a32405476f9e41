"""Stage ``resample``: trim / zero-end / resample every normalized trial and integrate it to an impulse profile.

In: ``paths.normalized``, ``paths.norm_stats``. Out: ``paths.profiles`` (``impulse``, ``force``, ``t``) and
``paths.index`` (one row per profile), docs/method.md §3.
"""

from __future__ import annotations

import pandas as pd
import typer

from forcelang import io
from forcelang.preprocess import profiles
from forcelang.tracking import stage_run


def main() -> None:
    params = io.load_params()
    paths = params["paths"]
    with stage_run("resample", params, keys=["preprocess"]) as run:
        table = pd.read_parquet(paths["normalized"])
        stats = pd.read_csv(paths["norm_stats"], dtype={"participant": str})
        settings = params["preprocess"]
        impulse, force, t, index = profiles(
            table, stats=stats, duration=float(settings["duration"]), steps=int(settings["steps"]),
            trim=str(settings["trim"]),
        )
        io.save_npz(paths["profiles"], impulse=impulse, force=force, t=t)
        io.write_parquet(paths["index"], index)
        ends = table["t"].map(lambda samples: samples[-1])
        run.log_metrics({"profiles": len(index), "trimmed_trials": int((ends > t[-1]).sum())})


if __name__ == "__main__":
    typer.run(main)

"""Stage ``roundtrip``: models/<MODEL>/ (every model of ``eval.models``) -> ``reports/roundtrip.csv``.

Every MVV phrase goes phrase -> force through each model and force -> phrase back through each model; the table
holds the share of phrases whose modifier, direction and both come back (see ``forcelang.roundtrip``).
"""

from __future__ import annotations

from pathlib import Path

from forcelang import io, tracking
from forcelang.models import load_model
from forcelang.roundtrip import cycle_table

MODELS_DIR = Path("models")
OUT = "reports/roundtrip.csv"


def main() -> None:
    params = io.load_params()
    with tracking.stage_run("roundtrip", params, keys=["eval.models"]) as run:
        models = {name: load_model(MODELS_DIR / name) for name in params["eval"]["models"]}
        table = cycle_table(models)
        io.write_csv(OUT, table)
        same = table[table["translator"] == table["describer"]]
        run.log_metrics({f"roundtrip.{r.translator}.phrase_back": float(r.phrase_back) for r in same.itertuples()})


if __name__ == "__main__":
    main()

"""Stage ``roundtrip``: ``<paths.models>/<MODEL>/`` (every declared model) -> ``paths.roundtrip``.

Every MVV phrase's text is mapped with ``translate.method`` and goes phrase -> force through each model and force -> phrase back through each model; the table
holds the share of phrases whose modifier, direction and both come back (see ``forcelang.roundtrip``).
"""

from __future__ import annotations

from pathlib import Path

import typer

from forcelang import io, tracking
from forcelang.mapping import phrase_reader
from forcelang.models import declared, load_model
from forcelang.roundtrip import cycle_table


def main() -> None:
    params = io.load_params()
    paths = params["paths"]
    with tracking.stage_run("roundtrip", params, keys=["models", "translate.method"]) as run:
        models = {name: load_model(Path(paths["models"]) / name) for name in declared(params)}
        table = cycle_table(models, read=phrase_reader(params), join=str(params["translate"]["direction_join"]))
        io.write_csv(paths["roundtrip"], table)
        same = table[table["translator"] == table["describer"]]
        run.log_metrics({f"roundtrip.{r.translator}.phrase_back": float(r.phrase_back) for r in same.itertuples()})


if __name__ == "__main__":
    typer.run(main)

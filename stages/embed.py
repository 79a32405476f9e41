"""Stage ``embed``: SBERT vectors of the 235 MVV phrases and of every distinct free-text phrase of the data set.

In: ``paths.index`` and params ``embed.sbert_model``, ``embed.direction_join``, ``embed.batch_size``. Out:
``paths.phrase_embeddings`` (``text``, ``modifier``, ``direction``, ``is_mvv``, ``vector``, ``model``),
read by the ``*_S`` models so that nothing later loads SBERT to encode the training phrases again.
"""

from __future__ import annotations

import time

import pandas as pd
import typer

from forcelang import io, sbert
from forcelang.phrases import PhraseTable, dataset_texts
from forcelang.tracking import stage_run


def main() -> None:
    params = io.load_params()
    paths = params["paths"]
    with stage_run("embed", params, keys=["embed"]) as run:
        name = str(params["embed"]["sbert_model"])
        start = time.perf_counter()
        join = str(params["embed"]["direction_join"])
        encoder = sbert.load_encoder(name)
        index = pd.read_parquet(paths["index"], columns=["phrase", "modifier", "direction"])
        table = PhraseTable.encode(
            encoder,
            extra_texts=dataset_texts(index, source=paths["index"], join=join),
            model=sbert.model_id(name),
            batch_size=int(params["embed"]["batch_size"]),
            join=join,
        )
        table.save_npz(paths["phrase_embeddings"])
        run.set_tags({"sbert_model": table.model, "direction_join": join})
        run.log_metrics(
            {"phrases": len(table.phrases), "dim": table.dim, "seconds": time.perf_counter() - start}
        )


if __name__ == "__main__":
    typer.run(main)

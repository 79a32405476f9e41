"""Stage ``embed_words``: the metric encoder's vectors of the words ModSim / DirSim compare (docs/method.md §6).

In: params ``metrics.sbert_model``, ``metrics.direction_join``. Out: ``paths.word_embeddings`` with
``word`` ("" + the 12 modifiers + the 18 direction texts such as "left up"), ``vector`` float32 (31, D), ``model`` and
``direction_join``.
"""

from __future__ import annotations

import numpy as np
import typer

from forcelang import io, sbert
from forcelang.phrases import metric_words
from forcelang.tracking import stage_run


def main() -> None:
    params = io.load_params()
    with stage_run("embed_words", params, keys=["metrics"]) as run:
        name = str(params["metrics"]["sbert_model"])
        join = str(params["metrics"]["direction_join"])
        words = metric_words(join)
        vectors = sbert.encode(sbert.load_encoder(name), words)
        io.save_npz(params["paths"]["word_embeddings"], word=np.array(words, dtype=str), vector=vectors,
                    model=np.array(sbert.model_id(name)), direction_join=np.array(join))
        run.set_tags({"metrics_sbert_model": sbert.model_id(name), "metrics_direction_join": join})
        run.log_metrics({"words": len(words), "dim": int(vectors.shape[1])})


if __name__ == "__main__":
    typer.run(main)

"""Stage ``train@MODEL``: fit one translator on the whole configured data set and save it to ``models/<MODEL>/``.

In: ``data/processed/profiles.npz`` (``impulse``), ``data/processed/index.parquet`` (the phrase labels, row ``i``
describing profile ``i``), and for the ``*_S`` models ``data/processed/phrase_embeddings.npz``; params ``<MODEL>``
and ``train`` (``threads``, ``precision``). Out: ``models/<MODEL>/`` (``config.json`` + weights), written atomically.
These are the models the ``translate`` / ``describe`` commands load.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import typer

from forcelang import io
from forcelang.models import binary_vector, make_model, model_class, save_model
from forcelang.models.training import set_threads
from forcelang.phrases import PhraseTable
from forcelang.tracking import stage_run

PROFILES = "data/processed/profiles.npz"
INDEX = "data/processed/index.parquet"
PHRASE_EMBEDDINGS = "data/processed/phrase_embeddings.npz"
MODELS_DIR = Path("models")


def main(model: str = typer.Argument(..., help="SVM_KNN, DMLP_B, DMLP_S, DAE_B or DAE_S")) -> None:
    params = io.load_params()
    cls = model_class(model)
    settings = params.get("train") or {}
    set_threads(int(settings.get("threads", 1)))
    with stage_run(f"train@{model}", params, keys=[model, "train", "binary"]) as run:
        impulse = io.load_npz(PROFILES)["impulse"]
        index = pd.read_parquet(INDEX, columns=["modifier", "direction"])
        if len(index) != len(impulse):
            raise ValueError(f"{INDEX} has {len(index)} rows but {PROFILES} holds {len(impulse)} profiles; rerun resample")
        phrases = list(zip(index["modifier"].tolist(), index["direction"].tolist()))
        table = PhraseTable.from_npz(PHRASE_EMBEDDINGS) if cls.phrase_encoding == "sbert" else None
        translator = make_model(model, params[model], phrase_table=table, binary=binary_vector(params, phrases),
                                precision=settings.get("precision"))
        translator.fit(impulse, phrases, progress=True)
        out = save_model(translator, MODELS_DIR / model)
        metrics = {"trials": len(phrases)}
        if hasattr(translator, "loss_"):  # the neural models' last full-batch training loss
            metrics["final_loss"] = translator.loss_
        run.log_metrics(metrics)
        run.log_artifacts(out, artifact_path=f"models/{model}")
        typer.echo(f"train@{model}: fitted on {len(phrases)} trials -> {out}")


if __name__ == "__main__":
    typer.run(main)

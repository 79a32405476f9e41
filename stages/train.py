"""Stage ``train_{b,s}@MODEL``: fit one translator on the whole configured data set, save it to
``<paths.models>/<MODEL>/``.

In: ``paths.profiles`` (``impulse``), ``paths.index`` (the phrase labels, row ``i`` describing profile ``i``),
``paths.norm_stats`` (the reference scale in newtons of the logged model), and for the SBERT models
``paths.phrase_embeddings``; params ``<MODEL>``, ``binary`` (binary models), ``train`` (``threads``, ``precision``,
``random_draws``, ``device``: the one fit runs there), and what the logged model translates with (``preprocess``,
``translate``, ``embed.sbert_model``). Out: ``<paths.models>/<MODEL>/`` (``config.json`` + weights), written
atomically: the models the ``translate`` / ``describe`` commands load. With tracking on, the run also logs the model
as an MLflow pyfunc model and registers it as ``forcelang-<MODEL>`` (``mlflow_models``; :mod:`forcelang.mlflow_model`).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import typer

from forcelang import io
from forcelang.models import make_model, phrase_vectors, save_model, spec
from forcelang.models.training import set_threads
from forcelang.tracking import stage_run


def main(model: str = typer.Argument(..., help="a model params.yaml declares under `models`")) -> None:
    params = io.load_params()
    paths = params["paths"]
    spec(params, model)  # an undeclared model is named before anything runs
    set_threads(int(params["train"]["threads"]))
    with stage_run(f"train@{model}", params, keys=[model, "train", "binary"], dataset="training") as run:
        impulse = io.load_npz(paths["profiles"])["impulse"]
        index = pd.read_parquet(paths["index"], columns=["modifier", "direction"])
        if len(index) != len(impulse):
            raise ValueError(f"{paths['index']} has {len(index)} rows but {paths['profiles']} holds "
                             f"{len(impulse)} profiles; rerun resample")
        phrases = list(zip(index["modifier"].tolist(), index["direction"].tolist()))
        vectors = phrase_vectors(params, model, phrases, paths["phrase_embeddings"])
        translator = make_model(params, model, phrase_vectors=vectors).fit(impulse, phrases, progress=True)
        out = save_model(translator, Path(paths["models"]) / model)
        metrics = {"trials": len(phrases)}
        if hasattr(translator, "loss_"):  # the neural models' last full-batch training loss
            metrics["final_loss"] = translator.loss_
        run.log_metrics(metrics)
        if "precision" in translator.params:  # the neural models: train.precision / train.device as resolved here
            run.set_tags({"precision": translator.params["precision"], "device": translator.device_})
        logged = run.log_translator(out, model=model, params=params, norm_stats=paths["norm_stats"])
        if logged is None:  # no MLflow model (mlflow_models.log false, tracking off): the files as run artifacts
            run.log_artifacts(out, artifact_path=f"models/{model}")
        where = "" if not logged else f", MLflow model {logged['model_uri']}" + (
            f" (forcelang-{model} version {logged['version']})" if logged["version"] else "")
        typer.echo(f"train@{model}: fitted on {len(phrases)} trials -> {out}{where}")


if __name__ == "__main__":
    typer.run(main)

"""Stage ``report``: ``paths.eval`` + ``paths.roundtrip`` + ``paths.published`` -> ``paths.report``: metrics.json,
results.parquet, figures/, examples.csv, README.md (with the paper's published values beside this run's)."""

from __future__ import annotations

import typer

from forcelang import faithful, io, tracking
from forcelang.models import declared
from forcelang.report import write_report


def main() -> None:
    params = io.load_params()
    paths = params["paths"]
    encoders = {"phrase": str(io.load_npz(paths["phrase_embeddings"])["model"]),
                "metric": str(io.load_npz(paths["word_embeddings"])["model"])}
    with tracking.stage_run("report", params, keys=["eval", "models"]) as run:
        run.set_tags({"phrase_encoder": encoders["phrase"], "metric_encoder": encoders["metric"],
                      "precision": str(params["train"]["precision"]),
                      "authors_code_config": str(not faithful.deviations(params)).lower()})
        summary = write_report(
            eval_dir=paths["eval"],
            index_path=paths["index"],
            profiles_path=paths["profiles"],
            out_dir=paths["report"],
            settings=params["eval"]["settings"],
            models=list(declared(params)),
            force_options=params["translate"],
            params=params,
            encoders=encoders,
            roundtrip_path=paths["roundtrip"],
            published_path=paths["published"],
        )
        run.log_metrics({f"{setting}.{model}.{metric}": stats["mean"]
                         for setting, by_model in summary.items()
                         for model, by_metric in by_model.items()
                         for metric, stats in by_metric.items()})
        run.log_artifacts(f"{paths['report']}/figures", artifact_path="figures")
        run.log_artifact(f"{paths['report']}/metrics.json")


if __name__ == "__main__":
    typer.run(main)

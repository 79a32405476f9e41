"""Stage ``report``: reports/eval/* + reports/roundtrip.csv -> reports/{metrics.json, results.parquet, figures/,
examples.csv, README.md}."""

from __future__ import annotations

from forcelang import faithful, io, tracking
from forcelang.report import write_report

PHRASES = "data/processed/phrase_embeddings.npz"
WORDS = "data/processed/word_embeddings.npz"


def main() -> None:
    params = io.load_params()
    ev = params["eval"]
    encoders = {"phrase": str(io.load_npz(PHRASES)["model"]), "metric": str(io.load_npz(WORDS)["model"])}
    with tracking.stage_run("report", params, keys=["eval"]) as run:
        run.set_tags({"phrase_encoder": encoders["phrase"], "metric_encoder": encoders["metric"],
                      "precision": str(params["train"]["precision"]),
                      "authors_code_config": str(not faithful.deviations(params)).lower()})
        summary = write_report(
            eval_dir="reports/eval",
            index_path="data/processed/index.parquet",
            profiles_path="data/processed/profiles.npz",
            out_dir="reports",
            settings=ev["settings"],
            models=ev["models"],
            smooth=int(params["translate"]["smooth"]),
            params=params,
            encoders=encoders,
            roundtrip_path="reports/roundtrip.csv",
        )
        run.log_metrics({f"{setting}.{model}.{metric}": stats["mean"]
                         for setting, by_model in summary.items()
                         for model, by_metric in by_model.items()
                         for metric, stats in by_metric.items()})
        run.log_artifacts("reports/figures", artifact_path="figures")
        run.log_artifact("reports/metrics.json")


if __name__ == "__main__":
    main()

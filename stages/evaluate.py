"""Stage ``evaluate_{b,s}@SETTING-MODEL``: train MODEL on every split of SETTING and score it.

``python -m stages.evaluate SETTING MODEL`` -> ``<paths.eval>/SETTING/MODEL/`` (see ``forcelang.evaluate``), with
the split checkpoints in ``<paths.checkpoints>/SETTING/MODEL/`` (``forcelang.checkpoints``), outside the output.
"""

from __future__ import annotations

from pathlib import Path

import typer

from forcelang import io, tracking
from forcelang.evaluate import Inputs, evaluate_setting
from forcelang.models import spec
from forcelang.progress import progress_enabled
from forcelang.protocol import ProtocolProgress, store_of


def main(setting: str = typer.Argument(..., help="a setting of eval.settings"),
         model: str = typer.Argument(..., help="a model params.yaml declares under `models`")) -> None:
    params = io.load_params()
    paths = params["paths"]
    splits_file = Path(paths["splits"]) / f"{setting}.json"  # written by the stage splits@SETTING
    splits = io.read_json(splits_file)
    if setting not in splits:
        raise SystemExit(f"{splits_file} has no setting {setting!r} (has {', '.join(splits)}); "
                         f"rerun `dvc repro splits@{setting}`")
    inputs = Inputs(
        profiles=Path(paths["profiles"]),
        index=Path(paths["index"]),
        words=Path(paths["word_embeddings"]),
        phrase_table=Path(paths["phrase_embeddings"]) if spec(params, model).encoding == "sbert" else None,
    )
    with tracking.stage_run(f"evaluate@{setting}-{model}", params, keys=[model, "train", "binary"],
                            dataset="evaluation") as run:
        summary = evaluate_setting(
            setting, model, splits=splits[setting], params=params, inputs=inputs,
            out_dir=Path(paths["eval"]) / setting / model, checkpoints=store_of(params, setting, model).folder,
            workers=params["eval"]["workers"],
            protocol=ProtocolProgress.scan(params, setting, model) if progress_enabled() else None,
        )
        log_setting(run, setting, model, summary.split_means, [s["name"] for s in splits[setting]])
        run.set_tags({"setting": setting, "model": model, "splits_fitted": str(len(summary.fitted)),
                      "splits_reused": str(len(summary.reused)), "precision": summary.precision,
                      "device": summary.device})


def log_setting(run: tracking.StageRun, setting: str, model: str, split_means, order: list[str]) -> None:
    """One nested run per (setting, model): per-split metrics as steps (in split order), means as summaries.

    The per-split series use the bare metric names (``PhraseSim`` at step i); the summaries docs/method.md §8 names
    (``in_distribution.DAE_B.PhraseSim``), which the stage and pipeline runs carry too.
    """
    step = {name: i for i, name in enumerate(order)}
    wide = split_means.pivot(index="split", columns="metric", values="value")
    summary = {f"{setting}.{model}.{metric}": float(v) for metric, v in wide.mean().items()}
    with run.nested(f"{setting}/{model}", params={"setting": setting, "model": model}) as child:
        for split, row in sorted(wide.iterrows(), key=lambda item: step.get(item[0], len(step))):
            child.log_metrics({str(m): float(v) for m, v in row.items()}, step=step.get(split, len(step)))
        child.log_metrics(summary)
    run.log_metrics(summary)


if __name__ == "__main__":
    typer.run(main)

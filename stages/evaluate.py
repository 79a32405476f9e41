"""Stage ``evaluate_{b,s}@SETTING-MODEL``: train MODEL on every split of SETTING and score it.

``python -m stages.evaluate SETTING MODEL`` -> ``reports/eval/SETTING/MODEL/`` (see ``forcelang.evaluate``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from forcelang import io, tracking
from forcelang.evaluate import Inputs, evaluate_setting, uses_phrase_table



def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m stages.evaluate", description=__doc__)
    parser.add_argument("setting")
    parser.add_argument("model")
    args = parser.parse_args(argv)
    params = io.load_params()
    splits_file = f"data/processed/splits/{args.setting}.json"  # written by the stage splits@SETTING
    splits = io.read_json(splits_file)
    if args.setting not in splits:
        raise SystemExit(f"{splits_file} has no setting {args.setting!r} (has {', '.join(splits)}); "
                         f"rerun `dvc repro splits@{args.setting}`")
    inputs = Inputs(
        profiles=Path("data/processed/profiles.npz"),
        index=Path("data/processed/index.parquet"),
        words=Path("data/processed/word_embeddings.npz"),
        phrases=Path("data/processed/phrase_embeddings.npz") if uses_phrase_table(args.model) else None,
    )
    with tracking.stage_run(f"evaluate@{args.setting}-{args.model}", params, keys=[args.model, "train", "binary"]) as run:
        summary = evaluate_setting(
            args.setting, args.model, splits=splits[args.setting], params=params, inputs=inputs,
            out_dir=f"reports/eval/{args.setting}/{args.model}", workers=params["eval"].get("workers", "auto"),
        )
        log_setting(run, args.setting, args.model, summary.split_means, [s["name"] for s in splits[args.setting]])
        run.set_tags({"setting": args.setting, "model": args.model, "splits_fitted": str(len(summary.fitted)),
                      "splits_reused": str(len(summary.reused))})


def log_setting(run: tracking.StageRun, setting: str, model: str, split_means, order: list[str]) -> None:
    """One nested run per (setting, model): per-split metrics as steps (in split order), means as summaries.

    The per-split series use the bare metric names (``PhraseSim`` at step i); the summaries the SPEC names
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
    main()

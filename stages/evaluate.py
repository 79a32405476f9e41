"""Stage ``evaluate_{b,s}@SETTING-MODEL``: train MODEL on every split of SETTING and score it.

``python -m stages.evaluate SETTING MODEL`` -> ``reports/eval/SETTING/MODEL/`` (see ``forcelang.evaluate``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from forcelang import io, tracking
from forcelang.evaluate import Inputs, evaluate_setting, uses_phrase_table

SPLITS = "data/processed/splits.json"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m stages.evaluate", description=__doc__)
    parser.add_argument("setting")
    parser.add_argument("model")
    args = parser.parse_args(argv)
    params = io.load_params()
    splits = io.read_json(SPLITS)
    if args.setting not in splits:
        raise SystemExit(f"{SPLITS} has no setting {args.setting!r} (has {', '.join(splits)}); rerun the splits stage")
    inputs = Inputs(
        profiles=Path("data/processed/profiles.npz"),
        index=Path("data/processed/index.parquet"),
        words=Path("data/processed/word_embeddings.npz"),
        phrases=Path("data/processed/phrase_embeddings.npz") if uses_phrase_table(args.model) else None,
    )
    with tracking.stage_run(f"evaluate@{args.setting}-{args.model}", params, keys=[args.model, "train"]) as run:
        summary = evaluate_setting(
            args.setting, args.model, splits=splits[args.setting], params=params, inputs=inputs,
            out_dir=f"reports/eval/{args.setting}/{args.model}", workers=params["eval"].get("workers", "auto"),
        )
        means = summary.split_means.groupby("metric")["value"].mean()
        run.log_metrics({str(m): float(v) for m, v in means.items()})
        run.set_tags({"setting": args.setting, "model": args.model, "splits_fitted": str(len(summary.fitted)),
                      "splits_reused": str(len(summary.reused))})


if __name__ == "__main__":
    main()

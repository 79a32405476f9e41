"""This project's half of the side-by-side with the authors' released code: the default pipeline on chosen splits.

Run from a checkout whose ``dvc repro embed embed_words splits@...`` has run on the data to compare (e.g.
``data.raw_dir: ../shared/data/digitized``). Picks the named splits of each setting from
``data/processed/splits/<setting>.json``, writes them with their trials' (participant, trial) keys to
``OUT/splits.json`` (what the external runner of the authors' code reads), evaluates every model on them with
``forcelang.evaluate.evaluate_setting`` (params.yaml as it is) and writes ``OUT/results.csv``
(setting, split, held_out, model, metric, value: per-split means), ready for ``bench/compare_runs.py``.

    python bench/side_by_side.py OUT in_distribution=seed00,seed01,seed02 ood_modifier=slightly,greatly \\
        ood_direction=backward,down
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import pandas as pd

from forcelang import io
from forcelang.evaluate import Inputs, evaluate_setting, uses_phrase_table

MODELS = ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_S"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("choice", nargs="+", help="SETTING=SPLIT,SPLIT,... (split names as in the splits file)")
    parser.add_argument("--models", nargs="+", default=MODELS)
    args = parser.parse_args()
    params = io.load_params()
    index = pd.read_parquet("data/processed/index.parquet")
    keys = {int(r.row): [str(r.participant), int(r.trial)] for r in index.itertuples()}
    chosen = {}
    for item in args.choice:
        setting, _, names = item.partition("=")
        available = {s["name"]: s for s in io.read_json(f"data/processed/splits/{setting}.json")[setting]}
        missing = [n for n in names.split(",") if n not in available]
        if missing:
            raise SystemExit(f"{setting}: no split(s) {missing}; the file has {', '.join(available)}")
        chosen[setting] = [available[n] for n in names.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    io.write_json(args.out / "splits.json", {
        setting: [{**s, "train_keys": [keys[r] for r in s["train"]], "test_keys": [keys[r] for r in s["test"]]}
                  for s in splits] for setting, splits in chosen.items()})
    frames = []
    for setting, splits in chosen.items():
        for model in args.models:
            start = time.perf_counter()
            inputs = Inputs(profiles=Path("data/processed/profiles.npz"), index=Path("data/processed/index.parquet"),
                            words=Path("data/processed/word_embeddings.npz"),
                            phrases=Path("data/processed/phrase_embeddings.npz") if uses_phrase_table(model) else None)
            summary = evaluate_setting(setting, model, splits=splits, params=params, inputs=inputs,
                                       out_dir=args.out / setting / model, workers=params["eval"]["workers"])
            frames.append(summary.split_means)
            io.write_csv(args.out / "results.csv", pd.concat(frames, ignore_index=True))
            print(f"{setting} {model}: {len(splits)} splits in {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()

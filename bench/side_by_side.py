"""This project's half of the side-by-side with the authors' released code: the default pipeline on chosen splits.

Run from a checkout whose ``dvc repro embed embed_words splits@...`` has run on the data to compare (e.g.
the shipped ``data/raw``), or name such a checkout with ``--root``. Picks the named splits of each
setting from ``<paths.splits>/<setting>.json``, writes them with their trials' (participant, trial) keys to
``OUT/splits.json`` (what the external runner of the authors' code reads), evaluates every model on them with
``forcelang.evaluate.evaluate_setting`` (params.yaml as it is) and writes ``OUT/results.csv``
(setting, split, held_out, model, metric, value: per-split means), ready for ``bench/compare_runs.py``.

    python bench/side_by_side.py OUT in_distribution=seed00,seed01,seed02 ood_modifier=slightly,greatly \\
        ood_direction=backward,down

Models: the authors' code has five (``forcelang.faithful.AUTHORS_MODELS``), and a side-by-side compares only
those; by default every one of them that ``params.yaml`` declares.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional

import pandas as pd
import typer

from forcelang import io
from forcelang.evaluate import Inputs, evaluate_setting
from forcelang.faithful import AUTHORS_MODELS
from forcelang.models import declared, spec

try:
    from bench import _cli
except ModuleNotFoundError:  # run as a file, python bench/side_by_side.py
    import _cli  # type: ignore[no-redef]


def main(
    out: Path = typer.Argument(..., help="folder for splits.json, results.csv and the evaluations"),
    choice: List[str] = typer.Argument(..., help="SETTING=SPLIT,SPLIT,... (split names as in the splits file)"),
    models: Optional[List[str]] = typer.Option(None, "--models", help="default: the authors' models declared here"),
    root: Path = typer.Option(Path("."), "--root", help="checkout whose data params.yaml's paths name (read only)"),
) -> None:
    params = io.load_params()
    names = list(models or [m for m in AUTHORS_MODELS if m in declared(params)])
    paths = {key: root / value for key, value in params["paths"].items()}
    index = pd.read_parquet(paths["index"])
    keys = {int(r.row): [str(r.participant), int(r.trial)] for r in index.itertuples()}
    chosen = {}
    for item in choice:
        setting, _, split_names = item.partition("=")
        available = {s["name"]: s for s in io.read_json(paths["splits"] / f"{setting}.json")[setting]}
        missing = [n for n in split_names.split(",") if n not in available]
        if missing:
            raise SystemExit(f"{setting}: no split(s) {missing}; the file has {', '.join(available)}")
        chosen[setting] = [available[n] for n in split_names.split(",")]
    out.mkdir(parents=True, exist_ok=True)
    io.write_json(out / "splits.json", {
        setting: [{**s, "train_keys": [keys[r] for r in s["train"]], "test_keys": [keys[r] for r in s["test"]]}
                  for s in splits] for setting, splits in chosen.items()})
    frames = []
    for setting, splits in chosen.items():
        for model in names:
            start = time.perf_counter()
            inputs = Inputs(profiles=paths["profiles"], index=paths["index"], words=paths["word_embeddings"],
                            phrase_table=paths["phrase_embeddings"] if spec(params, model).encoding == "sbert" else None)
            summary = evaluate_setting(setting, model, splits=splits, params=params, inputs=inputs,
                                       out_dir=out / setting / model, workers=params["eval"]["workers"])
            frames.append(summary.split_means)
            io.write_csv(out / "results.csv", pd.concat(frames, ignore_index=True))
            print(f"{setting} {model}: {len(splits)} splits in {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    _cli.run(main, variadic=["--models"])

"""Benchmark: how rough the translated force curves are, per differentiator, against the recorded trials.

Loads trained models (``<project>/models/<MODEL>``, from ``dvc repro``), turns every MVV phrase of the data into a
force curve with each differentiator (``translate.differentiator: difference`` with ``translate.smooth``, and
``savgol`` with ``translate.savgol_window`` / ``savgol_order``), and prints per model

- *roughness*: mean |F(t_i+1) - F(t_i)| per step over mean |F|, over the phrases and the three axes;
- *end*: mean |F(T)| over mean peak |F| (a spike at t = T shows here);
- *peak*: mean peak |F| in newtons;

beside the same figures of the recorded trials (the resampled forces of ``profiles.npz``, as measured). With
``--figure PATH`` it also draws one phrase's curve under both differentiators.

    python -m bench.bench_smoothing --project . --models DAE_S DMLP_S [--figure docs/translate-smoothing.png]
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import List, Optional

import numpy as np
import pandas as pd
import typer

from forcelang import io, vocab
from forcelang.preprocess import impulse_to_force
from forcelang.translate import ForceLanguage

try:
    from bench import _cli
except ModuleNotFoundError:  # run as a file, python bench/bench_smoothing.py
    import _cli  # type: ignore[no-redef]


def roughness(force: np.ndarray) -> dict[str, float]:
    """Figures of force curves (n, steps, 3) in N (module docstring)."""
    magnitude = np.abs(force)
    peak = magnitude.max(axis=1).max(axis=1)  # (n,)
    return {"roughness": float(np.abs(np.diff(force, axis=1)).mean() / magnitude.mean()),
            "end": float(magnitude[:, -1].max(axis=1).mean() / peak.mean()), "peak N": float(peak.mean())}


def main(
    project: Path = typer.Option(Path("."), "--project", help="project root holding params.yaml, models/, data/"),
    models: Optional[List[str]] = typer.Option(None, "--models", help="trained models (default DAE_S DMLP_S)"),
    figure: Optional[Path] = typer.Option(None, "--figure", help="draw one phrase's curve under both"),
    phrase: str = typer.Option("move gently forward", "--text", help="the text of --figure"),
) -> None:
    params = io.load_params(project / "params.yaml")
    paths = {k: project / v for k, v in params["paths"].items()}
    profiles = io.load_npz(paths["profiles"])
    index = pd.read_parquet(paths["index"])
    duration = float(params["preprocess"]["duration"])
    recorded = impulse_to_force(profiles["impulse"] * index["scale"].to_numpy()[:, None], duration=duration)
    phrases = sorted(set(zip(index["modifier"], index["direction"])) & set(vocab.MVV_PHRASES))
    variants = {
        "difference": {"differentiator": "difference"},
        "savgol": {"differentiator": "savgol"},
    }
    rows = [{"model": "recorded trials", "curve": "as measured", **roughness(recorded.transpose(0, 2, 1))}]
    curves = {}
    for name in models or ["DAE_S", "DMLP_S"]:
        for label, change in variants.items():
            run = copy.deepcopy(params)
            run["translate"].update(change)
            fl = ForceLanguage.load(paths["models"], name, params=run)
            force, _ = fl.phrase_to_force(phrases)
            setting = (f"smooth {run['translate']['smooth']}" if label == "difference" else
                       f"window {run['translate']['savgol_window']}, degree {run['translate']['savgol_order']}")
            rows.append({"model": name, "curve": f"{label} ({setting})", **roughness(force)})
            if figure is not None:
                curves[(name, label, setting)] = fl.translate(phrase)
    table = pd.DataFrame(rows)
    print(f"{len(phrases)} MVV phrases of the data, {len(index)} recorded trials")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if figure is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(curves), figsize=(3.2 * len(curves), 2.6), sharey=True, squeeze=False)
        for ax, ((name, label, setting), result) in zip(axes[0], curves.items()):
            for (axis, colour), f in zip(vocab.AXIS_COLOURS.items(), result.force.T):
                ax.plot(result.t, f, color=colour, lw=1, label=axis)
            ax.set_title(f"{name}, {label}\n({setting})", fontsize=8)
            ax.set_xlabel("t [s]", fontsize=8)
        axes[0, 0].set_ylabel("force [N]", fontsize=8)
        axes[0, 0].legend(fontsize=7)
        first = next(iter(curves.values()))
        fig.suptitle(f'"{phrase}" -> {vocab.phrase_label(*first.phrase)} ({first.similarity:.2f})', fontsize=9)
        fig.tight_layout()
        fig.savefig(figure, dpi=110)
        print(f"figure: {figure}")


if __name__ == "__main__":
    _cli.run(main, variadic=["--models"])

"""The report of docs/method.md §8: tables, 95% intervals, heatmaps, example translations and ``reports/README.md``.

Where it sits: last stage of the pipeline. ``python -m stages.report`` reads every
``<paths.eval>/<setting>/<MODEL>/{splits.parquet, trials.parquet, predictions.npz, fits.json}`` of
``eval.settings`` x the declared models (``params.yaml``'s ``models``) plus ``paths.profiles``, ``paths.index`` and writes into
``paths.report`` (``reports/``):

- ``results.parquet``: setting, split, held_out, model, metric, value (one row per setting, split, model, metric);
- ``metrics.json``: ``{setting: {model: {metric: {"mean": x, "ci95": [lo, hi]}}}}``. The unit of the interval is
  the split: the mean over splits of each split's test-trial mean, with a Student-t 95% interval over seeds
  (in_distribution), held-out words (ood_*) or participants (loso); a setting with one split gets [mean, mean];
- ``figures/<setting>.png``: the paper's heatmap (rows = metrics, columns = models, 3-decimal annotations, colour =
  the row's z-score across models, sign flipped for FPAcc, RdYlGn clipped to +-2);
- ``figures/<setting>_<METRIC>.png`` for ood_modifier, ood_direction and loso: rows = held-out word (participant),
  columns = models, coloured the same way per row;
- ``figures/examples_<setting>.png`` + ``examples.csv``: for a few test trials of the setting's first split, the
  reference force curves and each model's phrase->force prediction (force = first difference of the impulse / dt,
  N, x/y/z red/green/blue), titled with the phrase each model predicted from the reference force;
- ``README.md``: the configuration that produced the figures (the encoders, and every param that departs from the
  authors' code, ``forcelang.faithful``), the figures and a table of means with their intervals, the best model per
  metric in bold and whether its lead is *clear*: the best's mean lies outside the runner-up's interval and the
  runner-up's mean outside the best's; and the round-trip table of ``paths.roundtrip`` when given.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from forcelang import faithful, io, paper, roundtrip, vocab
from forcelang.metrics import LOWER_IS_BETTER, METRICS
from forcelang.rawdata import dataset_name, manifest_status
from forcelang.preprocess import impulse_to_force, predicted_force
from forcelang.splits import HELD_OUT

EXAMPLES_PER_SETTING = 3


# ---------------------------------------------------------------- numbers
def collect(eval_dir: str | os.PathLike, settings: Sequence[str], models: Sequence[str]) -> pd.DataFrame:
    """All split means of ``settings`` x ``models``: the ``results.parquet`` table."""
    frames = []
    for setting in settings:
        for model in models:
            path = Path(eval_dir) / setting / model / "splits.parquet"
            if not path.exists():
                raise FileNotFoundError(f"{path} is missing: run the evaluate stage of {setting} / {model} first")
            frames.append(pd.read_parquet(path))
    results = pd.concat(frames, ignore_index=True)
    return results[["setting", "split", "held_out", "model", "metric", "value"]]


def mean_ci95(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean and Student-t 95% interval of the mean; a single value gives a zero-width interval."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    mean = float(v.mean())
    if len(v) < 2:
        return mean, mean, mean
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
    return mean, mean - half, mean + half


def summarize(results: pd.DataFrame, settings: Sequence[str], models: Sequence[str]) -> dict[str, Any]:
    """The ``metrics.json`` content, in settings / models / ``METRICS`` order."""
    out: dict[str, Any] = {}
    for setting in settings:
        out[setting] = {}
        for model in models:
            rows = results[(results.setting == setting) & (results.model == model)]
            out[setting][model] = {}
            for metric in METRICS:
                mean, lo, hi = mean_ci95(rows.loc[rows.metric == metric, "value"])
                out[setting][model][metric] = {"mean": mean, "ci95": [lo, hi]}
    return out


def leaders(summary: Mapping[str, Any]) -> pd.DataFrame:
    """Per setting and metric: best and runner-up model and whether the lead is clear (see module docstring)."""
    rows = []
    for setting, by_model in summary.items():
        for metric in METRICS:
            ranked = sorted(by_model, key=lambda m: by_model[m][metric]["mean"], reverse=metric not in LOWER_IS_BETTER)
            best = by_model[ranked[0]][metric]
            second = by_model[ranked[1]][metric] if len(ranked) > 1 else None
            clear = second is not None and not (
                second["ci95"][0] <= best["mean"] <= second["ci95"][1]
                or best["ci95"][0] <= second["mean"] <= best["ci95"][1]
            )
            rows.append({"setting": setting, "metric": metric, "best": ranked[0],
                         "runner_up": ranked[1] if second else None, "clear": bool(clear)})
    return pd.DataFrame(rows)


def row_zscores(values: pd.DataFrame) -> pd.DataFrame:
    """Each row's z-score across columns (0 where a row is constant), sign flipped for lower-is-better rows
    (a row named FPAcc, or every row of an FPAcc per-word table: pass ``values.attrs['lower'] = True``)."""
    centred = values.sub(values.mean(axis=1), axis=0)
    std = values.std(axis=1, ddof=0).replace(0.0, np.nan)
    z = centred.div(std, axis=0).fillna(0.0)
    flip = [(r in LOWER_IS_BETTER) or values.attrs.get("lower", False) for r in values.index]
    return z.mul(np.where(flip, -1.0, 1.0), axis=0).clip(-2.0, 2.0)


# ---------------------------------------------------------------- figures
def heatmap(values: pd.DataFrame, path: Path, *, title: str, ylabel: str = "",
            annotations: np.ndarray | None = None) -> None:
    """Annotated (3 decimals, or the strings of ``annotations``) heatmap of ``values`` coloured by
    :func:`row_zscores` on RdYlGn, +-2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import seaborn as sns

    tall = 1.0 if annotations is None else 1.6
    fig, ax = plt.subplots(figsize=(1.5 + 1.3 * values.shape[1], 1.0 + 0.5 * tall * values.shape[0]))
    annot, fmt = (values.to_numpy(), ".3f") if annotations is None else (annotations, "")
    sns.heatmap(row_zscores(values), annot=annot, fmt=fmt, cmap="RdYlGn", vmin=-2, vmax=2,
                linewidths=0.5, cbar_kws={"label": "row z-score (FPAcc flipped)"}, ax=ax)
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    ax.set_xlabel("")
    ax.tick_params(axis="y", rotation=0)
    fig.tight_layout()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def paper_heatmap(ours: pd.DataFrame, published: pd.DataFrame, path: Path, *, title: str) -> None:
    """The paper's heatmap of this run (colour: this run's row z-scores), each cell annotated with this run's mean
    over the paper's published value (``-`` where the paper has none)."""
    paper = published.reindex(index=ours.index, columns=ours.columns)
    text = np.array([[f"{o:.3f}\n({'-' if pd.isna(p) else f'{p:.3f}'})" for o, p in zip(row_o, row_p)]
                     for row_o, row_p in zip(ours.to_numpy(), paper.to_numpy())])
    heatmap(ours, path, title=f"{title}: this run (paper)", annotations=text)


def setting_table(results: pd.DataFrame, setting: str, models: Sequence[str]) -> pd.DataFrame:
    """Metrics x models: the mean over splits (the paper's heatmap layout)."""
    sub = results[results.setting == setting]
    table = sub.groupby(["metric", "model"])["value"].mean().unstack("model")
    return table.reindex(index=list(METRICS), columns=list(models))


def held_out_table(results: pd.DataFrame, setting: str, metric: str, models: Sequence[str]) -> pd.DataFrame:
    """Held-out word (participant) x models for one metric, in split order."""
    sub = results[(results.setting == setting) & (results.metric == metric)]
    order = list(dict.fromkeys(sub["held_out"]))
    table = sub.pivot_table(index="held_out", columns="model", values="value", aggfunc="mean")
    table = table.reindex(index=order, columns=list(models))
    table.attrs["lower"] = metric in LOWER_IS_BETTER
    return table


def differentiation(options: Mapping[str, Any]) -> str:
    """How a predicted force curve was made, for a figure title."""
    if options["differentiator"] == "savgol":
        return f"Savitzky-Golay derivative, {options['savgol_window']} steps, degree {options['savgol_order']}"
    return f"first difference, smoothed over {options['smooth']} steps"


def examples(
    setting: str, eval_dir: Path, models: Sequence[str], *, profiles: Mapping[str, np.ndarray], index: pd.DataFrame,
    path: Path, force_options: Mapping[str, Any] | None = None,
) -> pd.DataFrame:
    """Draw ``figures/examples_<setting>.png``; return its table of predicted phrases (rows of ``examples.csv``).

    Forces are the derivative of the impulses: the reference's first difference, drawn as measured
    (:func:`forcelang.preprocess.impulse_to_force`), and the predictions' as ``forcelang translate`` makes them
    (:func:`forcelang.preprocess.predicted_force` with ``force_options``, the params' ``translate`` section; default
    a plain first difference).
    """
    options = force_options or {"differentiator": "difference", "smooth": 1}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials = {m: pd.read_parquet(eval_dir / setting / m / "trials.parquet") for m in models}
    preds = {m: io.load_npz(eval_dir / setting / m / "predictions.npz") for m in models}
    first = trials[models[0]]
    split = first["split"].iloc[0]
    test = first[first.split == split]
    picks = test.iloc[np.linspace(0, len(test) - 1, min(EXAMPLES_PER_SETTING, len(test))).round().astype(int)]
    t = np.asarray(profiles["t"], dtype=np.float64)
    duration = float(t[-1])
    by_row = index.set_index("row")
    fig, axes = plt.subplots(len(picks), 1 + len(models), figsize=(2.6 * (1 + len(models)), 2.2 * len(picks)),
                             sharex=True, squeeze=False)
    table = []
    for r, (_, trial) in enumerate(picks.iterrows()):
        row = int(trial["row"])
        info = by_row.loc[row]
        true_phrase = vocab.phrase_label(info["modifier"], info["direction"])
        curves = [("reference", f"true: {true_phrase}", profiles["impulse"][row] * float(info["scale"]))]
        for m in models:
            hit = np.flatnonzero((preds[m]["split"] == split) & (preds[m]["row"] == row))[0]
            scored = trials[m][(trials[m].split == split) & (trials[m].row == row)].iloc[0]
            predicted = vocab.phrase_label(scored["pred_modifier"], scored["pred_direction"])
            curves.append((m, f"-> {predicted}", preds[m]["impulse"][hit]))
            table.append({"setting": setting, "split": split, "row": row, "participant": str(info["participant"]),
                          "trial": int(info["trial"]), "true_phrase": true_phrase, "model": m,
                          "predicted_phrase": predicted, "FPAcc": float(scored["FPAcc"]),
                          "FDAcc": float(scored["FDAcc"])})
        for c, (name, label, impulse) in enumerate(curves):
            ax = axes[r, c]
            force = (impulse_to_force(impulse, duration=duration) if c == 0
                     else predicted_force(impulse, duration=duration, options=options))
            for (axis, colour), f in zip(vocab.AXIS_COLOURS.items(), force):
                ax.plot(t, f, color=colour, lw=1, label=axis)
            ax.set_title(f"{name}\n{label}", fontsize=7)
            ax.tick_params(labelsize=6)
        axes[r, 0].set_ylabel(f"row {row}\nforce [N]", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]", fontsize=7)
    axes[0, 0].legend(fontsize=6, loc="upper right")
    fig.suptitle(f"{setting}, split {split}: reference vs phrase->force of the true phrase ({differentiation(options)}"
                 "); titles: force->phrase",
                 fontsize=8)
    fig.tight_layout()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return pd.DataFrame(table)


# ---------------------------------------------------------------- README
def _cell(stats: Mapping[str, Any], bold: bool) -> str:
    text = f"{stats['mean']:.3f} [{stats['ci95'][0]:.3f}, {stats['ci95'][1]:.3f}]"
    return f"**{text}**" if bold else text


def fit_precisions(eval_dir: str | os.PathLike, settings: Sequence[str], models: Sequence[str],
                   field: str = "precision") -> list[str]:
    """The precisions the fits of ``settings`` x ``models`` ran in (``train.precision: auto`` resolves per machine),
    from each evaluation output's ``fits.json``; ``field="device"``: the devices they ran on (``train.device:
    auto``). Only the settings and models of this run count, whatever else ``eval_dir`` holds."""
    found: set[str] = set()
    for setting in settings:
        for model in models:
            path = Path(eval_dir) / setting / model / "fits.json"
            if path.is_file():
                found.update(io.read_json(path)[field])
    return sorted(found)


def configuration(params: Mapping[str, Any], encoders: Mapping[str, str],
                  precisions: Sequence[str] = (), devices: Sequence[str] = (), data: str = "") -> list[str]:
    """The report's statement of what produced it: data (by name: ``data``, e.g. what :func:`describe_data` says),
    encoders, and every departure from the authors' code."""
    ran = f" (the fits ran in {', '.join(precisions)})" if precisions else ""
    ran_on = f" (the fits ran on {', '.join(devices)})" if devices else ""
    data = data or f"`{dataset_name(params['data']['raw_dir'])}`"
    lines = ["## Configuration", "",
             f"- data: {data}, procedures {', '.join(params['data']['procedures'])}",
             f"- phrase encoder of the *_S models (`embed.sbert_model`): {encoders['phrase']}",
             f"- metric encoder of ModSim / DirSim (`metrics.sbert_model`): {encoders['metric']}",
             f"- training precision (`train.precision`): {params['train']['precision']}{ran}",
             f"- training device (`train.device`): {params['train']['device']}{ran_on}",
             f"- text -> phrase of `forcelang translate`, the served models and the round trip (`translate.method`): "
             f"{params['translate']['method']} (no figure of the paper depends on it; the paper's is nearest_phrase)"]
    departures = faithful.deviations(params)
    if not departures:
        lines.append("- every other param as the authors' released code (docs/method.md §9): this is the paper's configuration")
    else:
        lines.append("- departs from the authors' released code (docs/method.md §9) in: " + "; ".join(
            f"`{key}: {ours}` (code: {theirs})" for key, (ours, theirs) in departures.items()))
    return lines + [""]


def describe_data(raw_dir: str | os.PathLike, index: pd.DataFrame) -> str:
    """The data a run used, by name and with no machine path: ``data/raw`` (8 participants, 336 profiles; 16 files
    match SHA256SUMS)."""
    return (f"`{dataset_name(raw_dir)}` ({index['participant'].nunique()} participants, {len(index)} profiles; "
            f"{manifest_status(raw_dir)})")


def quick_notice(params: Mapping[str, Any]) -> list[str]:
    """The report's first line when the run's protocol is smaller than the paper's (:func:`paper.protocol_departures`)."""
    smaller = paper.protocol_departures(params)
    if not smaller:
        return []
    return [f"> **A quick run, not the paper's protocol**: {', '.join(smaller)}. `make repro` runs the paper's.", ""]


def against_paper(summary: Mapping[str, Any], published: pd.DataFrame,
                  figures: Mapping[str, str], source: str) -> list[str]:
    """The "Against the paper" section: per setting, every published cell beside this run's, then the claims."""
    cells = paper.against_published(summary, published)
    if cells.empty:
        return []
    lines = ["## Against the paper", "",
             f"The values of the paper's three heatmaps (`{source}`: the authors' code on their 10 participants) "
             "beside this run's mean and 95% interval. A published value **outside** the interval is one this run "
             "does not reproduce within its own spread over splits.", ""]
    for setting in summary:
        table = paper.published_table(cells, setting)
        if table:
            lines += [f"### {setting}", "", *table]
            if setting in figures:
                lines += [f"![{Path(figures[setting]).stem}]({figures[setting]})", ""]
    claims = paper.claims_table(summary)
    if claims:
        lines += ["### The paper's claims", "",
                  "Each ordering the paper's results section states, checked against this run's intervals. *Clear*: "
                  "the two intervals do not overlap.", "", *claims]
    return lines


def readme(summary: Mapping[str, Any], lead: pd.DataFrame, figures: Mapping[str, list[str]],
           n_splits: Mapping[str, int], *, config: Sequence[str] = (),
           cycles: pd.DataFrame | None = None, notice: Sequence[str] = (),
           against: Sequence[str] = ()) -> str:
    lines = [
        "# Results", "", *notice, *config,
        "Generated by the `report` stage (`dvc repro`); do not edit. Each cell: mean over splits of the split's "
        "test-trial mean, with its Student-t 95% interval over splits (seeds for in_distribution, held-out words for "
        "ood_*, participants for loso). Impulses in N·s; FPAcc lower is better, the rest higher. **Bold**: best "
        "model of the row. *clear*: the best's mean is outside the runner-up's interval and the runner-up's mean "
        "outside the best's.", "", *against,
    ]
    for setting, by_model in summary.items():
        models = list(by_model)
        lines += [f"## {setting} ({n_splits[setting]} splits)", "",
                  "| metric | " + " | ".join(models) + " | best | lead over runner-up |",
                  "| --- | " + " | ".join("---" for _ in models) + " | --- | --- |"]
        for metric in METRICS:
            row = lead[(lead.setting == setting) & (lead.metric == metric)].iloc[0]
            cells = [_cell(by_model[m][metric], m == row["best"]) for m in models]
            verdict = f"clear over {row['runner_up']}" if row["clear"] else f"within interval of {row['runner_up']}"
            lines.append(f"| {metric} | " + " | ".join(cells) + f" | {row['best']} | {verdict} |")
        lines.append("")
        for fig in figures.get(setting, []):
            lines.append(f"![{Path(fig).stem}]({fig})")
        lines.append("")
    lines += ["Example translations: `examples.csv`.", ""]
    if cycles is not None:
        n = int(cycles["phrases"].iloc[0])
        lines += ["## Round trip (the models trained on the whole data set)", "",
                  f"Each of the {n} MVV phrases translated to force by the row's model, then described by the "
                  "column's model: the share whose modifier and direction both come back (**bold**: the same "
                  "model both ways). Modifier and direction alone: `roundtrip.csv`.", "",
                  roundtrip.markdown(cycles), ""]
    return "\n".join(lines)


# ---------------------------------------------------------------- the stage
def write_report(
    *,
    eval_dir: str | os.PathLike,
    index_path: str | os.PathLike,
    profiles_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    settings: Sequence[str],
    models: Sequence[str],
    force_options: Mapping[str, Any] | None = None,
    params: Mapping[str, Any] | None = None,
    encoders: Mapping[str, str] | None = None,
    roundtrip_path: str | os.PathLike | None = None,
    published_path: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Write every report output (module docstring) into ``out_dir``; return the metrics.json content.

    ``params`` and ``encoders`` (``{"phrase": ..., "metric": ...}``, the model ids the embed stages recorded) give the
    configuration section; ``roundtrip_path`` the round-trip table; ``published_path`` the paper's values
    (:mod:`forcelang.paper`), drawn beside this run's."""
    eval_dir, out = Path(eval_dir), Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    results = collect(eval_dir, settings, models)
    summary = summarize(results, settings, models)
    lead = leaders(summary)
    profiles = io.load_npz(profiles_path)
    index = pd.read_parquet(index_path)

    published = paper.load_published(published_path) if published_path is not None else None
    expected: set[str] = set()
    figures: dict[str, list[str]] = {}
    paper_figures: dict[str, str] = {}
    example_tables = []
    for setting in settings:
        names = [f"{setting}.png"]
        ours = setting_table(results, setting, models)
        heatmap(ours, fig_dir / names[0], title=setting)
        if published is not None and not (grid := paper.published_grid(published, setting)).empty:
            name = f"{setting}_vs_paper.png"
            paper_heatmap(ours, grid, fig_dir / name, title=setting)
            paper_figures[setting] = f"figures/{name}"
            expected.add(name)
        if setting in HELD_OUT:  # one word (participant) per split: one row per split, a figure per metric
            for metric in METRICS:
                names.append(f"{setting}_{metric}.png")
                heatmap(held_out_table(results, setting, metric, models), fig_dir / names[-1],
                        title=f"{setting}: {metric}", ylabel=HELD_OUT[setting])
        names.append(f"examples_{setting}.png")
        example_tables.append(examples(setting, eval_dir, models, profiles=profiles, index=index,
                                       path=fig_dir / names[-1], force_options=force_options))
        figures[setting] = [f"figures/{n}" for n in names]
        expected.update(names)
    for stale in fig_dir.iterdir():  # figures of settings no longer run
        if stale.name not in expected:
            stale.unlink()

    n_splits = results.groupby("setting")["split"].nunique().to_dict()
    io.write_parquet(out / "results.parquet", results)
    io.write_json(out / "metrics.json", summary)
    io.write_csv(out / "examples.csv", pd.concat(example_tables, ignore_index=True))
    config = [] if params is None or encoders is None else configuration(
        params, encoders, fit_precisions(eval_dir, settings, models),
        fit_precisions(eval_dir, settings, models, "device"),
        data=describe_data(params["data"]["raw_dir"], index))
    cycles = pd.read_csv(roundtrip_path) if roundtrip_path is not None else None
    against = [] if published is None else against_paper(summary, published, paper_figures,
                                                            dataset_name(published_path))
    io.write_text(out / "README.md", readme(summary, lead, figures, n_splits, config=config, cycles=cycles,
                                            notice=quick_notice(params) if params is not None else [],
                                            against=against))
    return summary

"""Report from a small hand-made eval dir: every file, the metrics.json structure and its intervals."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from forcelang import io
from forcelang.metrics import METRICS
from forcelang.report import leaders, row_zscores, write_report

MODELS = ["SVM_KNN", "DMLP_B", "DMLP_S", "DAE_B", "DAE_S"]
SETTINGS = {"in_distribution": [("seed00", None), ("seed01", None), ("seed02", None)],
            "ood_modifier": [("slightly", "slightly"), ("greatly", "greatly")],
            "loso": [("p0", "p0"), ("p1", "p1")]}


@pytest.fixture
def reports(tmp_path):
    n = 6
    t = np.linspace(4 / 256, 4.0, 256)
    impulse = np.tile(np.arange(1, 257) / 256, 3)[None, :] * np.arange(1, n + 1)[:, None]
    io.save_npz(tmp_path / "profiles.npz", impulse=impulse.astype(np.float32), t=t)
    index = pd.DataFrame({"row": np.arange(n), "participant": ["p0", "p1"] * 3, "procedure": "phrase_to_force",
                          "trial": np.arange(n), "phrase": "", "modifier": ["slightly", "greatly", ""] * 2,
                          "direction": ["left", "up", "left-up"] * 2, "scale": 2.0})
    io.write_parquet(tmp_path / "index.parquet", index)
    for setting, splits in SETTINGS.items():
        for k, model in enumerate(MODELS):
            out = tmp_path / "eval" / setting / model
            means, trials = [], []
            for s, (name, held) in enumerate(splits):
                for j, metric in enumerate(METRICS):
                    means.append({"setting": setting, "split": name, "held_out": held, "model": model,
                                  "metric": metric, "value": 0.1 * k + 0.01 * s + j})
                for row in (s, s + 3):
                    trials.append({"split": name, "held_out": held, "row": row, "participant": index.participant[row],
                                   "trial": row, "modifier": index.modifier[row], "direction": index.direction[row],
                                   "pred_modifier": "", "pred_direction": "up", **{m: 0.5 for m in METRICS}})
            io.write_parquet(out / "splits.parquet", pd.DataFrame(means))
            tr = pd.DataFrame(trials)
            io.write_parquet(out / "trials.parquet", tr)
            io.save_npz(out / "predictions.npz", split=tr["split"].to_numpy(dtype=str), row=tr["row"].to_numpy(),
                        impulse=(impulse[tr["row"]] * 2 * (1 + 0.1 * k)).astype(np.float32))
    write_report(eval_dir=tmp_path / "eval", index_path=tmp_path / "index.parquet",
                 profiles_path=tmp_path / "profiles.npz", out_dir=tmp_path / "reports", settings=list(SETTINGS),
                 models=MODELS)
    return tmp_path / "reports"


def test_every_file_and_structure(reports):
    summary = io.read_json(reports / "metrics.json")
    assert list(summary) == list(SETTINGS)
    for setting in SETTINGS:
        assert list(summary[setting]) == MODELS
        for model in MODELS:
            assert list(summary[setting][model]) == list(METRICS)
            for stats_ in summary[setting][model].values():
                assert set(stats_) == {"mean", "ci95"} and len(stats_["ci95"]) == 2
    results = pd.read_parquet(reports / "results.parquet")
    assert list(results.columns) == ["setting", "split", "held_out", "model", "metric", "value"]
    assert len(results) == (3 + 2 + 2) * 5 * 5
    figs = {p.name for p in (reports / "figures").iterdir()}
    assert {"in_distribution.png", "ood_modifier.png", "loso.png", "examples_in_distribution.png"} <= figs
    assert {f"ood_modifier_{m}.png" for m in METRICS} | {f"loso_{m}.png" for m in METRICS} <= figs
    assert not any(n.startswith("in_distribution_") for n in figs)
    readme = (reports / "README.md").read_text()
    assert "](figures/in_distribution.png)" in readme and "**" in readme
    ex = pd.read_csv(reports / "examples.csv", keep_default_na=False)
    assert set(ex["model"]) == set(MODELS) and (ex["predicted_phrase"] == "Move up.").all()


def test_ci_is_student_t_over_splits(reports):
    summary = io.read_json(reports / "metrics.json")
    values = np.array([0.2 + 0.01 * s + 1 for s in range(3)])  # DMLP_S (k=2), FDAcc (j=1), seeds 0..2
    half = stats.t.ppf(0.975, 2) * values.std(ddof=1) / np.sqrt(3)
    got = summary["in_distribution"]["DMLP_S"]["FDAcc"]
    assert got["mean"] == pytest.approx(values.mean())
    assert got["ci95"] == pytest.approx([values.mean() - half, values.mean() + half])


def test_leaders_and_zscores():
    summary = {"s": {"A": {m: {"mean": 1.0, "ci95": [0.9, 1.1]} for m in METRICS},
                     "B": {m: {"mean": 2.0, "ci95": [1.5, 2.5]} for m in METRICS},
                     "C": {m: {"mean": 1.9, "ci95": [1.8, 2.0]} for m in METRICS}}}
    lead = leaders(summary).set_index("metric")
    assert lead.loc["FPAcc", "best"] == "A" and lead.loc["FPAcc", "clear"]
    assert lead.loc["FDAcc", "best"] == "B" and lead.loc["FDAcc", "runner_up"] == "C"
    assert not lead.loc["FDAcc", "clear"]
    z = row_zscores(pd.DataFrame({"A": [1.0, 1.0, 5.0], "B": [3.0, 1.0, 5.0]}, index=["FPAcc", "FDAcc", "ModSim"]))
    assert z.loc["FPAcc"].tolist() == [1.0, -1.0] and z.loc["FDAcc"].tolist() == [0.0, 0.0]



def test_the_papers_values_stand_beside_this_runs_with_a_figure_per_published_setting(reports, tmp_path):
    """With ``published_path``: an "Against the paper" section with every published cell of a setting this run has,
    its inside / outside mark, a ``<setting>_vs_paper.png`` per published setting (none for loso, which the paper
    does not publish), the claims; with quick params, the first line says it is a quick run."""
    from conftest import REPO, repo_params

    params = repo_params(epochs=8)
    params["data"]["raw_dir"] = str(REPO / "data" / "raw")
    write_report(eval_dir=tmp_path / "eval", index_path=tmp_path / "index.parquet",
                 profiles_path=tmp_path / "profiles.npz", out_dir=reports, settings=list(SETTINGS),
                 models=MODELS, params=params, encoders={"phrase": "P", "metric": "M"},
                 published_path=REPO / params["paths"]["published"])
    figs = {p.name for p in (reports / "figures").iterdir()}
    assert {"in_distribution_vs_paper.png", "ood_modifier_vs_paper.png"} <= figs
    assert "loso_vs_paper.png" not in figs and "ood_direction_vs_paper.png" not in figs
    readme = (reports / "README.md").read_text()
    lines = readme.splitlines()
    assert lines[2].startswith("> **A quick run, not the paper's protocol**") and "8 epochs" in lines[2]
    assert "## Against the paper" in readme and "### The paper's claims" in readme
    assert "](figures/in_distribution_vs_paper.png)" in readme
    assert "| SVM_KNN | FPAcc | 11.714 |" in readme  # the paper's value, beside this run's
    assert sum(line.startswith("| ") and line.count("|") == 6 and ("inside" in line or "outside" in line)
               for line in lines) == 50  # 25 cells of each of the two published settings this run has
    # the data by name: its path in the project, its size and the manifest's verdict; no machine path
    assert "- data: `data/raw` (2 participants, 6 profiles; 16 files match SHA256SUMS)" in readme
    assert str(REPO) not in readme


def test_the_configuration_names_the_fits_of_this_runs_settings_and_models_only(reports, tmp_path):
    """The configuration line says what precisions and devices the fits ran in, from the ``fits.json`` of each
    setting and model of this run; an evaluation folder left from a setting or model the run no longer has (here
    ``ood_direction``, and a model ``DAE_X``) does not leak into it."""
    from conftest import REPO, repo_params

    eval_dir = tmp_path / "eval"
    for setting in SETTINGS:
        for model in MODELS:
            io.write_json(eval_dir / setting / model / "fits.json", {"precision": ["fp32"], "device": ["cpu"]})
    for stale in (eval_dir / "ood_direction" / "DAE_B", eval_dir / "in_distribution" / "DAE_X"):
        stale.mkdir(parents=True)
        io.write_json(stale / "fits.json", {"precision": ["bf16"], "device": ["cuda"]})
    params = repo_params()
    params["data"]["raw_dir"] = str(REPO / "data" / "raw")
    write_report(eval_dir=eval_dir, index_path=tmp_path / "index.parquet", profiles_path=tmp_path / "profiles.npz",
                 out_dir=reports, settings=list(SETTINGS), models=MODELS, params=params,
                 encoders={"phrase": "P", "metric": "M"})
    lines = (reports / "README.md").read_text().splitlines()
    [precision] = [line for line in lines if line.startswith("- training precision")]
    [device] = [line for line in lines if line.startswith("- training device")]
    assert precision.endswith("(the fits ran in fp32)") and device.endswith("(the fits ran on cpu)")
    assert "bf16" not in precision and "cuda" not in device

"""A PNG of the MLflow UI's compare view of chosen runs of a project's store, taken with the browser tooling of
tests/test_mlflow_ui_browser.py (Debian's chromium driven by Playwright, the UI started as ``make mlflow-ui``
starts it). docs/ui/beyond-compare.png is

    python -m bench.ui_compare . --pipeline beyond --run in_distribution/AXIS_X --run in_distribution/DAE_B \
        --run loso/AXIS_X --run loso/DAE_B --out docs/ui/beyond-compare.png

``--pipeline`` names the pipeline run (a DVC experiment's name, or ``pipeline <date>`` for a ``dvc repro``); each
``--run`` a run below it by its name: an evaluation's ``<setting>/<MODEL>`` run, or a stage's (``train_s@AXIS_X``).
"""

from __future__ import annotations

import json
import os
import sys
import urllib.parse
from pathlib import Path
from typing import List

import typer

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))


def find_runs(root: Path, experiment: str, pipeline: str, names: List[str]) -> tuple[str, list[str]]:
    """The experiment id and the ids of the runs ``names`` below the newest pipeline run named ``pipeline``."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=os.environ.get("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}"))
    found = client.get_experiment_by_name(experiment)
    if found is None:
        raise SystemExit(f"{root}: no MLflow experiment {experiment!r}")
    runs = client.search_runs([found.experiment_id], max_results=50000)
    parents = sorted((r for r in runs if r.info.run_name == pipeline and "mlflow.parentRunId" not in r.data.tags),
                     key=lambda r: r.info.start_time, reverse=True)
    if not parents:
        raise SystemExit(f"no pipeline run named {pipeline!r} in experiment {experiment!r}")
    children: dict[str, list] = {}
    for r in runs:
        children.setdefault(r.data.tags.get("mlflow.parentRunId", ""), []).append(r)
    below, todo = {}, [parents[0].info.run_id]
    while todo:
        for child in children.get(todo.pop(), []):
            below.setdefault(child.info.run_name, child.info.run_id)
            todo.append(child.info.run_id)
    missing = [n for n in names if n not in below]
    if missing:
        raise SystemExit(f"no runs {missing} below pipeline run {pipeline!r} (it holds {sorted(below)})")
    return found.experiment_id, [below[n] for n in names]


def main(
    root: Path = typer.Argument(..., help="the project folder whose store (mlflow.db) the UI shows"),
    pipeline: str = typer.Option(..., "--pipeline", help="the pipeline run: a DVC experiment's name"),
    run: List[str] = typer.Option(..., "--run", help="a run below it, by name (repeatable)"),
    experiment: str = typer.Option("forcelang", "--experiment", help="tracking.experiment"),
    out: Path = typer.Option(..., "--out", help="the PNG to write"),
) -> None:
    from playwright.sync_api import sync_playwright

    from conftest import mlflow_ui
    from test_mlflow_ui_browser import CHROMIUM, TIMEOUT_MS, VIEWPORT, screenshot

    root = root.resolve()
    experiment_id, ids = find_runs(root, experiment, pipeline, run)
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "HOME": str(root),
           **({"MLFLOW_TRACKING_URI": os.environ["MLFLOW_TRACKING_URI"]} if "MLFLOW_TRACKING_URI" in os.environ else {})}
    query = urllib.parse.urlencode({"runs": json.dumps(ids), "experiments": json.dumps([experiment_id])})
    with mlflow_ui(root, env) as (base, _), sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        try:
            page = browser.new_context(viewport={**VIEWPORT, "height": 1000}).new_page()
            page.set_default_timeout(TIMEOUT_MS)
            page.goto(f"{base}/#/compare-runs?{query}")
            page.get_by_role("rowheader", name="Run Name:", exact=True).wait_for()
            close_assistant = page.locator('[data-component-id="mlflow.assistant.chat_panel.close"]')
            if close_assistant.is_visible():
                close_assistant.click()
            page.get_by_role("switch", name="Metrics - Show diff only").click()
            page.get_by_text("Parameters", exact=True).first.click()  # folded: the metrics come up under the runs
            out.parent.mkdir(parents=True, exist_ok=True)
            path = screenshot(page, out.parent, out.stem)
        finally:
            browser.close()
    print(f"{path}: the compare view of {', '.join(run)} in pipeline run {pipeline!r}")


if __name__ == "__main__":
    typer.run(main)

"""The MLflow UI of ``make mlflow-ui`` in a headless Chromium, on what two real pipeline runs logged.

A tiny project (two simulated participants, one model, one setting, 2 seeds, 3 epochs) is reproduced with tracking
on, ``dvc repro`` and then ``dvc exp run -n latent-32 -S DAE_B.latent_dim=32`` as docs/mlflow.md's "Comparing runs"
does, so the store holds two pipeline runs with their stage runs. The UI is started as ``make mlflow-ui`` starts it,
and the browser checks what a user looks at: the experiment's run list with a pipeline run expanded into its stage
runs, the model the train stage logged, and the compare view of the two pipeline runs with the one param that
differs. Each view is saved as a PNG: into a temporary folder, or where ``FORCELANG_UI_SCREENSHOTS`` says
(``FORCELANG_UI_SCREENSHOTS=docs/ui``, relative to the repository, regenerates the pictures of docs/mlflow.md).

The browser is Debian's ``chromium`` (``make browser``), driven by Playwright (the ``dev`` extra); without either
every test here is skipped and says which is missing. The selectors are MLflow 3's own (roles, labels, the
ag-grid run table's ``row-id`` / ``col-id``); a new MLflow UI may need them updated.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import pytest
import yaml

from conftest import copy_project, mlflow_ui, with_packaged_encoder

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
CHROMIUM = shutil.which("chromium")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None, reason="no chromium: run `make browser` (Debian's chromium package)"),
    pytest.mark.skipif(importlib.util.find_spec("playwright") is None,
                       reason="no playwright: run `make install` (it is in the dev extra)"),
]

MODEL, EXPERIMENT = "DAE_B", "forcelang"
CHANGED_PARAM, BASE_VALUE, EXP_VALUE = "DAE_B.latent_dim", "16", "32"
EXP_RUN = "latent-32"  # the DVC experiment, and so the name of its pipeline run
BASELINE_RUN = re.compile(r"^pipeline \d{4}-\d\d-\d\d \d\d:\d\d:\d\d$")  # a `dvc repro` outside an experiment
STAGES = {"ingest", "normalize", "resample", "embed", "embed_words", "splits@in_distribution",
          f"evaluate_b@in_distribution-{MODEL}", f"train_b@{MODEL}", "roundtrip", "report"}
NESTED = f"in_distribution/{MODEL}"  # the evaluation stage's run per (setting, model)
REGISTERED_MODEL = f"forcelang-{MODEL}"
VIEWPORT = {"width": 1280, "height": 800}
TIMEOUT_MS = 90_000  # a cold UI load takes 10-15 s on a busy 2-core machine
NAME_COLUMN, MODELS_COLUMN = "attributes.`Run Name`", "attributes.`Models`"
# The run table as [{col-id: text}], one per run, top to bottom: ag-grid draws each row in two parts (pinned and
# scrolled columns) that share a row-id, and keeps them in the DOM in no particular order (row-index is the place).
TABLE_JS = """() => {
  const rows = {};
  for (const cell of document.querySelectorAll('[role=row][row-id] [role=gridcell][col-id]')) {
    const row = cell.closest('[role=row]');
    (rows[row.getAttribute('row-id')] ??= {index: Number(row.getAttribute('row-index'))})[
      cell.getAttribute('col-id')] = cell.innerText.trim();
  }
  return Object.values(rows).sort((a, b) => a.index - b.index);
}"""


def sh(*args: str, cwd: Path) -> str:
    env = {"PATH": f"{VENV_BIN}:/usr/bin:/bin", "HOME": str(cwd), "FORCELANG_QUIET": "1"}
    done = subprocess.run([shutil.which(args[0], path=env["PATH"]), *args[1:]], cwd=cwd, env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(args)} failed:\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    return done.stdout


def tiny_params(params: dict) -> dict:
    """The shipped params cut to one model, one setting and seconds of training, tracking on (failing loudly)."""
    params = with_packaged_encoder(params)
    for name in {*params["models"]["binary"], *params["models"]["sbert"]} - {MODEL}:
        del params[name]
    params["models"] = {"binary": {MODEL: "dae"}, "sbert": {}}
    params[MODEL].update(epochs=3, latent_dim=int(BASE_VALUE))
    params["preprocess"]["steps"] = 64
    params["eval"].update(settings=["in_distribution"], workers=1)
    params["eval"]["in_distribution"]["seeds"] = 2
    params["tracking"].update(enabled=True, experiment=EXPERIMENT, on_error="fail")
    return params


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """The tiny project after its baseline ``dvc repro`` and the ``latent-32`` experiment."""
    from forcelang.simulate import simulate_study

    root = copy_project(tmp_path_factory.mktemp("ui"))
    (root / "params.yaml").write_text(yaml.safe_dump(tiny_params(yaml.safe_load((root / "params.yaml").read_text())),
                                                     sort_keys=False))
    simulate_study(root / "data" / "raw", participants=2, seed=0)
    (root / ".gitignore").write_text("mlflow.db*\nmlartifacts/\nmlflow-ui.log\n")
    sh("git", "config", "user.name", "forcelang tests", cwd=root)
    sh("git", "config", "user.email", "tests@forcelang.invalid", cwd=root)
    sh("git", "add", "-A", cwd=root)
    sh("git", "commit", "-qm", "tiny project", cwd=root)  # `dvc exp run` needs a commit to branch from
    sh("dvc", "repro", cwd=root)
    sh("dvc", "exp", "run", "-n", EXP_RUN, "-S", f"{CHANGED_PARAM}={EXP_VALUE}", cwd=root)
    return root


@pytest.fixture(scope="module")
def ui(project) -> Iterator[str]:
    env = {"PATH": f"{VENV_BIN}:/usr/bin:/bin", "HOME": str(project)}
    with mlflow_ui(project, env) as (base, _):
        yield base


@pytest.fixture(scope="module")
def browser() -> Iterator["playwright.sync_api.Browser"]:
    from playwright.sync_api import sync_playwright

    # Playwright's own browser build is a download from a host outside the package registries: Debian's instead
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def page(browser) -> Iterator["playwright.sync_api.Page"]:
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(TIMEOUT_MS)
    try:
        yield context.new_page()
    finally:
        context.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    """Where the screenshots go: ``FORCELANG_UI_SCREENSHOTS`` (relative to the repository), else a temporary folder."""
    wanted = os.environ.get("FORCELANG_UI_SCREENSHOTS")
    folder = REPO / wanted if wanted else tmp_path_factory.mktemp("screenshots")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def screenshot(page, folder: Path, name: str) -> Path:
    """A PNG of ``page`` (full page, which for MLflow's single-page app is the viewport: it scrolls inside),
    quantized to 256 colours (a UI needs no more; a third of the size)."""
    from PIL import Image

    path = folder / f"{name}.png"
    partial = path.with_suffix(".part.png")
    page.screenshot(path=partial, full_page=True)
    with Image.open(partial) as image:
        image.convert("RGB").quantize(colors=256).save(partial, optimize=True)
    partial.replace(path)
    return path


def open_experiment(page, base: str) -> None:
    """Open the experiment's run list as a user does: the "Model training" side of MLflow 3 (its GenAI side shows an
    experiment's traces, not its runs), then the experiment; the assistant panel closed, the side bar folded."""
    page.goto(base + "/")
    page.get_by_text("Model training", exact=True).click()
    page.get_by_role("link", name=EXPERIMENT, exact=True).first.click()
    page.get_by_role("link", name=EXP_RUN, exact=True).wait_for()
    close_assistant = page.locator('[data-component-id="mlflow.assistant.chat_panel.close"]')
    if close_assistant.is_visible():
        close_assistant.click()
    page.get_by_role("button", name="Toggle sidebar").click()


def run_table(page) -> list[dict[str, str]]:
    """The visible rows of the run table, each ``{"name": run name, col-id: cell text}``, top to bottom."""
    rows = page.evaluate(TABLE_JS)
    return [{**row, "name": row[NAME_COLUMN].splitlines()[-1]} for row in rows]  # the line after the run's colour


def name_cell(page, name: str):
    """The run table's name cell of run ``name`` (its link, the colour dot and the unfold button)."""
    return page.locator(f'[role=gridcell][col-id="{NAME_COLUMN}"]').filter(
        has=page.get_by_role("link", name=name, exact=True))


def expand(page, name: str, child: str) -> None:
    """Unfold run ``name`` (the button before its name) and wait for its run ``child``."""
    name_cell(page, name).get_by_role("button").click()
    page.get_by_role("link", name=child, exact=True).wait_for()


def baseline_name(page) -> str:
    names = [row["name"] for row in run_table(page)]
    found = [n for n in names if BASELINE_RUN.match(n)]
    assert len(found) == 1, f"expected one baseline pipeline run among {names}"
    return found[0]


def test_experiment_lists_both_pipeline_runs_and_their_stage_runs(ui, page, shots):
    open_experiment(page, ui)
    baseline = baseline_name(page)
    assert sorted(row["name"] for row in run_table(page)) == sorted([baseline, EXP_RUN])  # stage runs folded

    expand(page, baseline, f"train_b@{MODEL}")
    expand(page, f"evaluate_b@in_distribution-{MODEL}", NESTED)
    names = [row["name"] for row in run_table(page)]
    assert set(names) == {baseline, EXP_RUN, NESTED} | STAGES and len(names) == len(STAGES) + 3
    # the (setting, model) run sits right under its evaluation stage, both under the baseline
    assert names.index(NESTED) == names.index(f"evaluate_b@in_distribution-{MODEL}") + 1
    assert names.index(baseline) < min(names.index(stage) for stage in STAGES)
    screenshot(page, shots, "runs")


def test_models_column_shows_the_model_the_train_stage_logged(ui, page, shots):
    open_experiment(page, ui)
    expand(page, baseline_name(page), f"train_b@{MODEL}")
    models = {row["name"]: row.get(MODELS_COLUMN, "") for row in run_table(page)}
    assert re.fullmatch(rf"{REGISTERED_MODEL}\s+v1", models[f"train_b@{MODEL}"]), models  # the first version
    assert all(models[name] == "-" for name in models if name != f"train_b@{MODEL}"), models

    page.get_by_role("link", name=f"train_b@{MODEL}", exact=True).click()
    page.get_by_text(re.compile(r"^Logged models \(1\)$")).wait_for()  # below the fold, under the params
    assert page.get_by_role("link", name=REGISTERED_MODEL).first.is_visible()  # "Registered models", on the right
    screenshot(page, shots, "train-run")


def test_compare_view_of_the_two_pipeline_runs_shows_the_param_that_differs(project, ui, page, shots):
    from forcelang.tracking import flatten_params

    logged = set(flatten_params(yaml.safe_load((project / "params.yaml").read_text())))  # on both pipeline runs
    open_experiment(page, ui)
    baseline = baseline_name(page)
    for name in (baseline, EXP_RUN):  # folded, so ticking a pipeline run ticks it alone
        row = page.locator("[role=row][row-id]").filter(has=name_cell(page, name))
        row.get_by_role("checkbox", name=re.compile("toggle row selection")).check()
    page.get_by_role("button", name="Compare", exact=True).click()
    page.wait_for_url(re.compile(r"#/compare-runs\?"))

    def table_row(header: str):
        return page.get_by_role("row").filter(has=page.get_by_role("rowheader", name=header, exact=True))

    def row_headers() -> set[str]:
        return {header.strip() for header in page.get_by_role("rowheader").all_inner_texts()}

    table_row(CHANGED_PARAM).wait_for()
    assert logged <= row_headers()  # every param, the equal ones too
    for section in ("Parameters", "Metrics"):
        page.get_by_role("switch", name=f"{section} - Show diff only").click()
    table_row(f"{MODEL}.epochs").wait_for(state="detached")
    assert row_headers() & logged == {CHANGED_PARAM}
    runs = table_row("Run Name:").get_by_role("cell").all_inner_texts()
    values = table_row(CHANGED_PARAM).get_by_role("cell").all_inner_texts()
    assert dict(zip((r.strip() for r in runs), (v.strip() for v in values))) == {baseline: BASE_VALUE,
                                                                                 EXP_RUN: EXP_VALUE}
    page.get_by_text("Run details", exact=True).evaluate("heading => heading.scrollIntoView({block: 'start'})")
    screenshot(page, shots, "compare")

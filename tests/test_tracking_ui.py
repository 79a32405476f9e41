"""A real ``mlflow server`` (started as ``make mlflow-ui`` does) serving what the stages logged, over its REST API.

One pipeline is logged straight into the project's SQLite store, another over HTTP to the server; both must be
visible through the server with their runs, per-split metric histories and artifacts.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml

from conftest import mlflow_ui

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]

STAGE_SCRIPT = textwrap.dedent('''
    import sys
    from pathlib import Path

    import yaml

    from forcelang.tracking import stage_run

    name = sys.argv[1]
    params = yaml.safe_load(Path("params.yaml").read_text())
    with stage_run(name, params, keys=["MODEL"]) as run:
        out = Path(f"out_{name}.txt")
        out.write_text(name)
        run.log_artifact(out)
        with run.nested(f"in_distribution/{name}") as child:
            for split in range(3):
                child.log_metrics({"PhraseSim": 0.5 + 0.1 * split}, step=split)
            child.log_metrics({f"in_distribution.{name}.PhraseSim": 0.6})
''')
# Stands in for `dvc repro`: two stage processes with the same configuration, so they share one pipeline run.
FAKE_DVC = textwrap.dedent('''
    import subprocess, sys
    for stage in ("first", "second"):
        subprocess.run([sys.executable, "stage.py", stage], check=True)
''')


def get_json(url: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.load(response)


def clean_env() -> dict[str, str]:
    """No DVC or MLflow settings of ours, and this checkout's forcelang importable from the temporary repo."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DVC_", "MLFLOW_"))}
    return {**env, "PYTHONPATH": str(REPO)}


def run_pipeline(root: Path, experiment: str, tracking_uri: str | None) -> None:
    params = {"MODEL": {"latent_dim": 16}, "tracking": {"enabled": True, "experiment": experiment, "on_error": "fail"}}
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    env = clean_env()
    if tracking_uri:
        env["MLFLOW_TRACKING_URI"] = tracking_uri
    done = subprocess.run([sys.executable, str(root / "bin" / "dvc")], cwd=root, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "MLflow tracking failed" not in done.stderr


def check_pipeline(api: str, base: str, experiment: str) -> None:
    experiment_id = get_json(f"{api}/experiments/get-by-name?experiment_name={experiment}")["experiment"][
        "experiment_id"]
    runs = get_json(f"{api}/runs/search", {"experiment_ids": [experiment_id], "max_results": 100})["runs"]
    tags = [{t["key"]: t["value"] for t in r["data"].get("tags", [])} for r in runs]
    assert len(runs) == 5 and [t["forcelang.kind"] for t in tags].count("pipeline") == 1
    assert sorted(t["mlflow.runName"] for t in tags if t["forcelang.kind"] != "pipeline") == [
        "first", "in_distribution/first", "in_distribution/second", "second"]
    by_name = {t["mlflow.runName"]: r["info"]["run_id"] for t, r in zip(tags, runs)}
    history = get_json(f"{api}/metrics/get-history?" + urllib.parse.urlencode(
        {"run_id": by_name["in_distribution/second"], "metric_key": "PhraseSim"}))["metrics"]
    assert sorted((int(m.get("step", 0)), round(m["value"], 6)) for m in history) == [(0, 0.5), (1, 0.6), (2, 0.7)]
    parent = next(r for t, r in zip(tags, runs) if t["forcelang.kind"] == "pipeline")
    summaries = {m["key"]: m["value"] for m in parent["data"]["metrics"]}
    assert summaries == {"in_distribution.first.PhraseSim": 0.6, "in_distribution.second.PhraseSim": 0.6}
    listed = get_json(f"{api}/artifacts/list?run_id={by_name['first']}")["files"]
    assert [f["path"] for f in listed] == ["out_first.txt"]
    artifact_url = f"{base}/get-artifact?" + urllib.parse.urlencode({"path": "out_first.txt",
                                                                     "run_uuid": by_name["first"]})
    with urllib.request.urlopen(artifact_url, timeout=30) as response:  # what the UI's artifact viewer fetches
        assert response.read() == b"first"


def test_mlflow_server_serves_runs_logged_directly_and_over_http(tmp_path):
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")  # marks the repo root the UI and the stages resolve
    (tmp_path / "stage.py").write_text(STAGE_SCRIPT)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "dvc").write_text(FAKE_DVC)
    run_pipeline(tmp_path, "forcelang", tracking_uri=None)  # straight into <repo>/mlflow.db
    assert (tmp_path / "mlflow.db").is_file()

    with mlflow_ui(tmp_path, clean_env()) as (base, log):
        assert f"MLflow UI: {base}" in log.read_text()
        run_pipeline(tmp_path, "over-http", tracking_uri=base)
        api = f"{base}/api/2.0/mlflow"
        check_pipeline(api, base, "forcelang")
        check_pipeline(api, base, "over-http")

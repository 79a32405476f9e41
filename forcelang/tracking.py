"""MLflow tracking of pipeline stages (placeholder API; the MLflow implementation lands with the tracking issue).

Stages call::

    with stage_run("ingest", params) as run:
        run.log_metrics({...}, step=None)
        run.log_artifact(path)
        with run.nested("in_distribution/DAE_B", params={...}) as child: ...
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Iterator, Mapping


class StageRun:
    """Handle of one MLflow run; every method is a no-op when tracking is off."""

    def log_params(self, params: Mapping[str, Any]) -> None: ...

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None: ...

    def set_tags(self, tags: Mapping[str, str]) -> None: ...

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None: ...

    def log_artifacts(self, folder: str | Path, artifact_path: str | None = None) -> None: ...

    @contextlib.contextmanager
    def nested(self, name: str, params: Mapping[str, Any] | None = None) -> Iterator["StageRun"]:
        yield StageRun()


@contextlib.contextmanager
def stage_run(stage: str, params: Mapping[str, Any], *, keys: list[str] | None = None) -> Iterator[StageRun]:
    """Run ``stage`` under the pipeline's parent run; ``keys`` selects the params sections the stage reads."""
    yield StageRun()

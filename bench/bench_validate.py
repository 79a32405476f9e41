"""Benchmark: peak memory and time of validating and loading one large participant folder.

Run from the repo root::

    python -m bench.bench_validate [--mb 200] [--keep PATH]

Writes a synthetic participant (``trials.csv`` + a ``forces.csv`` of about ``--mb`` MB: 1000 phrase_to_force
trials of equal length at 1 kHz from t = 0, forces with four decimals, as the digitized data) into a temporary
folder (or ``--keep PATH``, reused when it exists), then runs, each in a fresh Python process:

- ``validate``: ``forcelang.rawdata.validate_path(folder)`` (what ``forcelang validate`` runs);
- ``load_raw``: ``forcelang.rawdata.load_raw(folder)`` (what the ``ingest`` stage runs).

The child measures ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` once its imports are done (the baseline: the
interpreter, numpy, pandas, pyarrow, pandera) and again after the call; it prints both, the net (peak - baseline),
the net as a multiple of the forces.csv size, and the wall time of the call.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd
import typer

REPO = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, resource, sys, time
from forcelang.rawdata import load_raw, validate_path
def rss():  # ru_maxrss is in KiB on Linux
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
base = rss()
start = time.perf_counter()
if sys.argv[1] == "validate":
    problems = validate_path(sys.argv[2])
    assert not problems, problems[:3]
else:
    table, issues = load_raw(sys.argv[2])
    assert issues.empty and len(table)
seconds = time.perf_counter() - start
print(json.dumps({"baseline": base, "peak": rss(), "seconds": seconds}))
"""


def write_participant(folder: Path, mb: float, seed: int = 0) -> Path:
    """A valid participant of about ``mb`` MB of forces.csv under ``folder``; returns the forces.csv path."""
    folder.mkdir(parents=True, exist_ok=True)
    rows_per_mb = 1e6 / 52  # "phrase_to_force,123,1.234,-12.3456,3.4567,-0.1234\n"
    trials = 1000
    samples = max(2, int(mb * rows_per_mb / trials))
    pd.DataFrame({"procedure": "phrase_to_force", "trial": range(trials), "phrase": "move slowly left",
                  "modifier": "slowly", "direction": "left"}).to_csv(folder / "trials.csv", index=False)
    rng = np.random.default_rng(seed)
    with open(folder / "forces.csv", "w", encoding="utf-8", newline="") as fh:
        fh.write("procedure,trial,t,fx,fy,fz\n")
        for trial in range(trials):
            forces = np.round(rng.normal(0.0, 15.0, (samples, 3)), 4)
            pd.DataFrame({"procedure": "phrase_to_force", "trial": trial, "t": np.round(np.arange(samples) / 1000, 3),
                          "fx": forces[:, 0], "fy": forces[:, 1], "fz": forces[:, 2]}).to_csv(
                fh, header=False, index=False, lineterminator="\n")
    return folder / "forces.csv"


def measure(what: str, folder: Path) -> dict:
    """Run ``what`` (validate or load_raw) on ``folder`` in a fresh process; its baseline, peak and seconds."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", _CHILD, what, str(folder)], env=env, cwd=REPO, check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(mb: float = typer.Option(200.0, help="Size of the synthetic forces.csv in MB."),
         keep: Optional[Path] = typer.Option(None, help="Write (or reuse) the participant here, not in a temp dir.")
         ) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = keep if keep is not None else Path(tmp) / "p00"
        forces = folder / "forces.csv"
        if not forces.is_file():
            write_participant(folder, mb)
        size = forces.stat().st_size
        print(f"forces.csv: {size / 1e6:.1f} MB ({folder})")
        print(f"{'call':<10} {'baseline MB':>12} {'peak MB':>9} {'net MB':>8} {'net / file':>11} {'seconds':>8}")
        for what in ("validate", "load_raw"):
            m = measure(what, folder)
            net = m["peak"] - m["baseline"]
            print(f"{what:<10} {m['baseline'] / 1e6:>12.0f} {m['peak'] / 1e6:>9.0f} {net / 1e6:>8.0f} "
                  f"{net / size:>10.2f}x {m['seconds']:>8.1f}")


if __name__ == "__main__":
    typer.run(main)

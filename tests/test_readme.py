"""Every command of the README's shell blocks, pasted as written, on a small project that `make repro` has run.

The project is the real one on a simulated study of 3 participants, with a short protocol (in-distribution only,
2 seeds, 2-epoch fits) and tracking on, so that the registry holds what a user's `make repro` registers. Its
``.venv`` is a link to this environment, which each line's shell activates first, as the README says. Each line
runs in the README's order, in one shell per line: servers (``make mlflow-ui``, ``forcelang serve``) are started, must
answer, and are stopped; ``dvc queue start`` is followed by waiting for the queue; a placeholder path or file the
README names (``/path/to/recording/p08``, ``recording.csv``) is made first. The few lines that are not run say why
in :data:`NOT_RUN`; a README line that is neither run nor listed there fails the test, so a new command cannot go
untested.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import copy_project, free_port, with_packaged_encoder

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.executable).parent.parent

pytestmark = pytest.mark.slow

#: README lines that this test does not run, and why.
NOT_RUN = {
    "make repro": "the fixture runs `dvc repro` on the small project instead of the paper's protocol",
    "source .venv/bin/activate": "every line runs in a shell where it was run (README: First steps)",
    "make test": "this is the test suite",
    "make repro-quick": "the quick protocol takes minutes more; the fixture's run covers every stage",
    "python -m bench.bench_commands": "a benchmark, not a step of the user's loop",
    "make repro-beyond": "the full protocol with loso takes hours; AXIS_X through the pipeline is "
                         "tests/test_pipeline_e2e.py's, the params file's flags tests/test_cli.py's",
    "python -m bench.beyond_paper table reports/eval --model AXIS_X": "it reads the evaluations of `make repro-beyond`",
}
#: Lines that start a server: what must answer before it is stopped.
SERVERS = {"make mlflow-ui": "/health", "forcelang serve": "/ping"}


def readme_commands() -> list[str]:
    """The command lines of the README's shell blocks (``` fences without a language, or bash/sh), in order,
    without their trailing comments."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    lines = []
    for block in re.findall(r"^```(?:bash|sh)?\n(.*?)^```", text, flags=re.M | re.S):
        for line in block.splitlines():
            command = re.sub(r"\s+#.*$", "", line).strip()
            if command and not command.startswith("#"):
                lines.append(command)
    return lines


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    from forcelang.simulate import simulate_study

    root = copy_project(tmp_path_factory.mktemp("readme") / "forcelang")
    for name in ("Makefile", "pyproject.toml"):  # `make ...` lines; mtimes kept, so `make install` is up to date
        subprocess.run(["cp", "-p", str(REPO / name), str(root / name)], check=True)
    (root / ".venv").symlink_to(VENV)
    simulate_study(root / "data" / "raw", participants=3, seed=0)
    params = with_packaged_encoder(yaml.safe_load((root / "params.yaml").read_text()))
    params["eval"].update(settings=["in_distribution"], workers=1)
    params["eval"]["in_distribution"]["seeds"] = 2
    for section in params.values():
        if isinstance(section, dict) and "epochs" in section:
            section["epochs"] = 2
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    shell("git add -A && git -c user.name=t -c user.email=t@t commit -qm project", root)
    shell("dvc repro", root)
    return root


def environment() -> dict[str, str]:
    """A user's shell before activation: this environment's scripts are not on PATH."""
    keep = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "DVC_", "VIRTUAL_ENV"))}
    return {**keep, "PATH": "/usr/bin:/bin", "FORCELANG_QUIET": "1", "GIT_AUTHOR_NAME": "t",
            "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}


def shell(command: str, cwd: Path, timeout: float = 900) -> str:
    """Run ``command`` as the README's reader does: in bash, with the environment activated."""
    done = subprocess.run(["bash", "-c", f"source .venv/bin/activate && {command}"], cwd=cwd, env=environment(),
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"`{command}` failed ({done.returncode}):\n{done.stdout[-3000:]}\n" \
                                 f"{done.stderr[-3000:]}"
    return done.stdout + done.stderr


def serve(command: str, cwd: Path, path: str) -> None:
    """Start ``command`` (a server), wait for ``path`` to answer 200, stop it."""
    port = free_port()
    env = {**environment(), "PORT": str(port), "FORCELANG_SERVE_PORT": str(port)}
    log = cwd / "server.log"
    with open(log, "w") as out:
        server = subprocess.Popen(["bash", "-c", f"source .venv/bin/activate && exec {command}"], cwd=cwd, env=env,
                                  stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while True:
            assert server.poll() is None, f"`{command}` exited: {log.read_text()[-3000:]}"
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as answer:
                    assert answer.status == 200
                    return
            except OSError:
                assert time.monotonic() < deadline, f"`{command}` did not answer {path}: {log.read_text()[-3000:]}"
                time.sleep(1)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


def wait_for_queue(cwd: Path) -> None:
    deadline = time.monotonic() + 1200
    while re.search(r"\b(Queued|Running)\b", status := shell("dvc queue status", cwd)):
        assert time.monotonic() < deadline, f"the queue did not finish:\n{status}"
        time.sleep(3)
    assert "Failed" not in status, status


def make_placeholders(command: str, cwd: Path) -> None:
    """What a line names that a user brings: a participant folder to add, a recording to describe."""
    if "/path/to/recording/p08" in command:
        from forcelang.simulate import simulate_study

        (cwd.parent / "recording").mkdir(exist_ok=True)
        simulate_study(cwd.parent / "incoming", participants=1, seed=8)
        (cwd.parent / "incoming" / "p00").rename(cwd.parent / "recording" / "p08")
    if "recording.csv" in command:
        t = np.linspace(0.0, 3.0, 200)
        push = np.clip(t / 2.0, 0.0, 1.0) * 3.0
        pd.DataFrame({"t": t, "fx": 0.0 * t, "fy": push, "fz": 0.0 * t}).to_csv(cwd / "recording.csv", index=False)


def test_every_readme_command_runs_as_written(project):
    commands = readme_commands()
    assert len(commands) >= 15, commands  # the blocks were found
    ran = []
    for command in commands:
        if command in NOT_RUN:
            continue
        make_placeholders(command, project)
        pasted = command.replace("/path/to/recording", str(project.parent / "recording"))
        server = next((path for start, path in SERVERS.items() if command.startswith(start)), None)
        if server is not None:
            serve(pasted, project, server)
        else:
            output = shell(pasted, project)
            if command.endswith("dvc queue start"):
                wait_for_queue(project)
            if "forcelang translate" in command:
                assert "confidence" in output and list((project / "translations").glob("*.csv"))
            if "forcelang describe" in command:
                assert "(empty phrase)" not in output and output.strip()
        ran.append(command)
    gone = set(NOT_RUN) - set(commands)
    assert not gone, f"NOT_RUN lists lines the README no longer has: {gone}"
    assert any("dvc queue start" in c for c in ran) and any(c.startswith("forcelang serve") for c in ran)

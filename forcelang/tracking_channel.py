"""How a stage reaches its MLflow tracking agent (:mod:`forcelang.tracking_agent`): one JSON line per call, one per
answer.

- Through the agent server of this interpreter and this forcelang code, where the system has Unix sockets: a process
  that has imported mlflow once and forks a session for each stage that connects. A session starts in milliseconds,
  takes the stage's working directory, environment and script name, and then runs as an agent process of the stage's
  own would. The server's socket lives in a folder of the temporary directory that only this user may enter
  (``forcelang-<uid>/``); the server leaves once no stage has connected for :data:`SERVER_IDLE_S`.
- Otherwise (no Unix sockets, a folder that another user owns or may write), through an agent process of its own
  on pipes, which imports mlflow itself.

Nothing here imports mlflow: a stage pays for it only in the agent's process.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import os
import select
import socket
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO

SERVER_IDLE_S = 30  # the server leaves once no stage has connected for this long
CLOSE_TIMEOUT_S = 600  # for an agent to finish logging once the stage is done (a model upload included)
START_TIMEOUT_S = 20  # for a new server to open its socket


class Channel:
    """The lines to and from one stage's agent."""

    def __init__(self, writer: IO[str], reader: IO[str], *, on_error: str, uri: str,
                 process: subprocess.Popen | None = None, sock: socket.socket | None = None) -> None:
        self.writer, self.reader, self.on_error, self.uri = writer, reader, on_error, uri
        self._process, self._sock = process, sock

    def send(self, call: dict) -> bool:
        """Send one call; False when the agent is gone."""
        try:
            self.writer.write(json.dumps(call, default=str) + "\n")
            self.writer.flush()
            return True
        except (OSError, ValueError):
            return False

    def answer(self, timeout: float | None = None) -> dict | None:
        """The agent's next answer; None when it is gone or took longer than ``timeout`` seconds."""
        try:
            if timeout is not None and not select.select([self.reader], [], [], timeout)[0]:
                return None
            line = self.reader.readline()
        except (OSError, ValueError):
            return None
        return json.loads(line) if line else None

    def close(self) -> dict | None:
        """Ask the agent to finish, wait for its last answer (None: it is gone or hung, and is stopped)."""
        answer = self.answer(CLOSE_TIMEOUT_S) if self.send({"op": "close"}) else None
        for stream in (self.writer, self.reader, self._sock):
            with contextlib.suppress(OSError, ValueError, AttributeError):
                stream.close()
        if self._process is not None:
            if answer is None:
                self._process.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._process.wait(timeout=CLOSE_TIMEOUT_S)
        return answer

    def forget(self) -> None:
        """In a forked child of the stage: let go of the channel's descriptors without a word to the agent, so that
        only the stage itself can end the session."""
        for stream in (self.writer, self.reader, self._sock):
            with contextlib.suppress(OSError, ValueError, AttributeError):
                os.close(stream.fileno())


def open_channel(on_error: str, uri: str, script: str) -> Channel:
    """A channel to a new agent session for the stage ``script``: the server's if it can be reached or started,
    else an agent process of its own. Raises OSError when neither starts."""
    sock = _server_socket()
    if sock is not None:
        channel = Channel(sock.makefile("w", encoding="utf-8"), sock.makefile("r", encoding="utf-8"),
                          on_error=on_error, uri=uri, sock=sock)
        hello = {"cwd": os.getcwd(), "env": dict(os.environ), "argv0": script, "uri": uri}
        if channel.send(hello):
            return channel
        channel.close()
    process = subprocess.Popen([sys.executable, "-m", "forcelang.tracking_agent", script, uri],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_agent_env())
    return Channel(process.stdin, process.stdout, on_error=on_error, uri=uri, process=process)


def server_folder() -> Path | None:
    """This user's private folder for agent servers, None where it cannot be trusted (another owner, or group or
    others may enter it)."""
    folder = Path(tempfile.gettempdir()) / f"forcelang-{os.getuid()}"
    try:
        folder.mkdir(mode=0o700, exist_ok=True)
        found = folder.lstat()
    except OSError:
        return None
    if not stat.S_ISDIR(found.st_mode) or found.st_uid != os.getuid() or found.st_mode & 0o077:
        return None
    return folder


MAX_SOCKET_PATH = 103  # bytes of a Unix socket's path: 107 on Linux, 103 on macOS


def server_path() -> Path | None:
    """The socket of the agent server for this interpreter and this forcelang code; None where the temporary
    directory's path is too long for a socket's."""
    folder = server_folder()
    path = None if folder is None else folder / f"agent-{_code_key()}.sock"
    return path if path is not None and len(os.fsencode(path)) <= MAX_SOCKET_PATH else None


def _server_socket() -> socket.socket | None:
    """A connection to the agent server, started first if none listens; None where there can be none."""
    path = server_path()
    if path is None or not hasattr(socket, "AF_UNIX"):
        return None
    try:
        with open(path.with_suffix(".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one starter at a time; a server leaves only while holding it
            sock = _connect(path)
            if sock is None:
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()  # a server that died without cleaning up
                with open(path.with_suffix(".log"), "w") as log:
                    server = subprocess.Popen(
                        [sys.executable, "-m", "forcelang.tracking_agent", "--server", str(path), str(SERVER_IDLE_S)],
                        stdin=subprocess.DEVNULL, stdout=log, stderr=log, cwd=path.parent, env=_agent_env(),
                        start_new_session=True)
                deadline = time.monotonic() + START_TIMEOUT_S
                while sock is None and server.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.01)
                    sock = _connect(path)
            return sock
    except OSError:
        return None


def _connect(path: Path) -> socket.socket | None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(str(path))
        return sock
    except OSError:
        sock.close()
        return None


def _agent_env() -> dict[str, str]:
    """The environment of an agent: this one's, with this process's forcelang first on the import path."""
    import forcelang

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(forcelang.__file__).parents[1]), env.get("PYTHONPATH")]))
    return env


@functools.cache
def _code_key() -> str:
    """Names the server by what it runs: the interpreter, and the path and content of every forcelang module."""
    import forcelang

    package = Path(forcelang.__file__).parent
    digest = hashlib.sha256(f"{sys.executable}\0{package}\0".encode())
    for file in sorted(package.rglob("*.py")):
        digest.update(file.relative_to(package).as_posix().encode() + b"\0" + file.read_bytes())
    return digest.hexdigest()[:16]


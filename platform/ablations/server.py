"""The embedded tracking server: a local ``mlflow server`` over SQLite under the runs root.

Workers never open the SQLite file (it locks under many writers): every run, metric and artifact goes
through this one server, which also proxies artifacts (``mlflow-artifacts:/`` URIs) to
``<runs>/artifacts``. The server is recorded in ``<runs>/server.json`` so that a second command on the
same runs root (a sweep while ``ablations ui`` is open, or a rerun) reuses it instead of racing on the
database. Only the process that started a server stops it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

RUNS_DIR_ENV = "ABLATIONS_RUNS_DIR"
HOST = "127.0.0.1"
START_TIMEOUT_S = 120.0


class ServerError(RuntimeError):
    """The tracking server could not be started (the message says why and where its log is)."""


class Unreachable(ServerError):
    """A tracking server or Ray cluster given by address does not answer (the message says what was tried)."""


@dataclass(frozen=True)
class ServerInfo:
    """A running tracking server, as recorded in ``server.json``."""

    host: str
    """Interface it listens on (loopback unless asked otherwise)."""
    port: int
    """TCP port."""
    pid: int
    """Process id of the ``mlflow server`` process (leader of its process group)."""
    runs_root: str
    """Absolute runs root whose database and artifacts it serves."""

    @property
    def uri(self) -> str:
        return f"http://{self.host}:{self.port}"


def resolve_runs_root(runs_dir: str | Path | None = None) -> Path:
    """``--runs-dir``, else ``$ABLATIONS_RUNS_DIR``, else ``./runs``; absolute, not created."""
    chosen = runs_dir or os.environ.get(RUNS_DIR_ENV) or "runs"
    return Path(chosen).expanduser().resolve()


def free_port(host: str = HOST) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_is_free(port: int, host: str = HOST) -> bool:
    """True if nothing listens on ``port`` (connections lingering in TIME_WAIT do not count)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
        return True


def healthy(uri: str, timeout_s: float = 2.0) -> bool:
    """True if ``uri``/health answers 200."""
    try:
        with urllib.request.urlopen(f"{uri}/health", timeout=timeout_s) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _record(root: Path) -> Path:
    return root / "server.json"


def running_server(root: Path) -> ServerInfo | None:
    """The server recorded for ``root`` if its process is alive and healthy, else None."""
    try:
        data = json.loads(_record(root).read_text())
        info = ServerInfo(**data)
    except (OSError, ValueError, TypeError):
        return None
    if info.runs_root != str(root) or not _pid_alive(info.pid) or not healthy(info.uri):
        return None
    return info


def server_command(root: Path, *, host: str, port: int, backend_store_uri: str | None = None) -> list[str]:
    """The ``mlflow server`` command line for ``root`` (one worker: this is a 2-core laptop default).

    ``backend_store_uri`` replaces the SQLite file under ``root`` (e.g. a PostgreSQL URI, as on a cluster).
    """
    return [
        sys.executable, "-m", "mlflow", "server",
        "--host", host,
        "--port", str(port),
        "--workers", "1",
        "--backend-store-uri", backend_store_uri or f"sqlite:///{root / 'mlflow.db'}",
        "--artifacts-destination", str(root / "artifacts"),
    ]  # fmt: skip


def _server_env() -> dict[str, str]:
    env = dict(os.environ)
    # The job-execution feature spawns ~8 huey consumer processes that outlive a SIGTERM; sweeps do
    # not use it, and on 2 cores it costs seconds of startup and hundreds of MB.
    env["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] = "false"
    return env


def start_server(
    root: Path, *, host: str = HOST, port: int | None = None, backend_store_uri: str | None = None
) -> tuple[subprocess.Popen, ServerInfo]:
    """Start an ``mlflow server`` for ``root`` and wait until /health answers; ``ServerError`` if not."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "artifacts").mkdir(exist_ok=True)
    port = port or free_port(host)
    log_path = root / "server.log"
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(
            server_command(root, host=host, port=port, backend_store_uri=backend_store_uri),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=_server_env(),
            cwd=root,
            # Own process group: stopping it also stops the uvicorn child it spawns.
            start_new_session=True,
        )
    info = ServerInfo(host=host, port=port, pid=proc.pid, runs_root=str(root))
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace").splitlines()[-15:]
            raise ServerError(
                f"mlflow server exited with code {proc.returncode}; see {log_path}:\n" + "\n".join(tail)
            )
        if healthy(info.uri, timeout_s=1.0):
            return proc, info
        time.sleep(0.2)
    stop_server(proc)
    raise ServerError(f"mlflow server did not answer {info.uri}/health within {START_TIMEOUT_S:.0f} s; see {log_path}")


def stop_server(proc: subprocess.Popen, *, timeout_s: float = 15.0) -> None:
    """Stop a server started by ``start_server`` (its whole process group)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=timeout_s)
    # The uvicorn child may linger a moment after its parent: make sure the group is gone.
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "server.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@contextlib.contextmanager
def embedded_server(root: Path, *, host: str = HOST, port: int | None = None) -> Iterator[ServerInfo]:
    """Yield a healthy server for ``root``: the recorded one if alive, else a new one stopped on exit."""
    with _locked(root):
        existing = running_server(root)
        if existing is None:
            proc, info = start_server(root, host=host, port=port)
            _record(root).write_text(json.dumps(asdict(info)))
    if existing is not None:
        yield existing
        return
    try:
        yield info
    finally:
        stop_server(proc)
        with _locked(root), contextlib.suppress(OSError, ValueError):
            if json.loads(_record(root).read_text()).get("pid") == info.pid:
                _record(root).unlink()

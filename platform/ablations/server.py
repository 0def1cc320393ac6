"""The embedded tracking server: a local ``mlflow server`` over SQLite under the runs root.

Workers never open the SQLite file (it locks under many writers): every run, metric and artifact goes
through this one server, which also proxies artifacts (``mlflow-artifacts:/`` URIs) to
``<runs>/artifacts``. The server is recorded in ``<runs>/server.json`` so that a second command on the
same runs root (a sweep while ``ablations ui`` is open, a second sweep, or a rerun) reuses it instead of
racing on the database.

Its lifetime is its users': each command that uses it holds a shared ``flock`` on ``<runs>/server.users``
(the kernel drops it when the command dies, ``kill -9`` included). The last user to leave stops it; a
watchdog process (``python -m ablations.server watch``, recorded in ``server.watch.json``) stops it
within seconds of its last user dying without leaving, so no server is orphaned for ever. A server
someone else started and still owns (``ablations ui``, or a command of an older version) is left to its
owner while that lives. ``server.lock`` serialises starting, adopting and stopping.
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

from ablations.processes import alive, owner_of, process_start, stop_group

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


def _record(root: Path) -> Path:
    return root / "server.json"


def running_server(root: Path) -> ServerInfo | None:
    """The server recorded for ``root`` if its process is alive and healthy, else None."""
    try:
        data = json.loads(_record(root).read_text())
        info = ServerInfo(**data)
    except (OSError, ValueError, TypeError):
        return None
    if info.runs_root != str(root) or not alive(info.pid) or not healthy(info.uri):
        return None
    return info


def server_command(root: Path, *, host: str, port: int, backend_store_uri: str | None = None) -> list[str]:
    """The ``mlflow server`` command line for ``root`` (one worker: this is a 2-core laptop default).

    ``backend_store_uri`` replaces the SQLite file under ``root`` (e.g. a PostgreSQL URI, as on a cluster).
    """
    return [
        sys.executable,
        "-m",
        "mlflow",
        "server",
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        "1",
        "--backend-store-uri",
        backend_store_uri or f"sqlite:///{root / 'mlflow.db'}",
        "--artifacts-destination",
        str(root / "artifacts"),
    ]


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
            raise ServerError(f"mlflow server exited with code {proc.returncode}; see {log_path}:\n" + "\n".join(tail))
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


USERS = "server.users"
WATCH = "server.watch.json"
WATCH_POLL_S = 1.0


@contextlib.contextmanager
def _lease(root: Path) -> Iterator[None]:
    """Hold a shared lock on ``server.users`` while using the server (the fd is not inherited by children)."""
    fd = os.open(root / USERS, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)
        yield
    finally:
        os.close(fd)


def in_use(root: Path) -> bool:
    """True while some live process holds a lease on ``root``'s server."""
    try:
        fd = os.open(root / USERS, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


@dataclass(frozen=True)
class Watch:
    """The watchdog of a server, as recorded in ``server.watch.json``."""

    server_pid: int
    server_start: int
    watchdog_pid: int
    owner_pid: int = 0
    """The process that started the server outside ``embedded_server`` and stops it itself (``ablations ui``,
    an older version's sweep); 0 if the server lives only for its leases."""
    owner_start: int = 0


def _read_watch(root: Path) -> Watch | None:
    try:
        return Watch(**json.loads((root / WATCH).read_text()))
    except (OSError, ValueError, TypeError):
        return None


def _owned(watch: Watch | None) -> bool:
    return bool(watch and watch.owner_pid and alive(watch.owner_pid, watch.owner_start))


def _ensure_watchdog(root: Path, info: ServerInfo, *, started_here: bool) -> None:
    """Give the server a live watchdog (one already watching it is kept). Called under ``server.lock``."""
    start = process_start(info.pid) or 0
    watch = _read_watch(root)
    if watch is not None and watch.server_pid == info.pid and watch.server_start == start:
        if alive(watch.watchdog_pid):
            return
        owner = watch.owner_pid, watch.owner_start
    else:
        owner = (0, 0) if started_here else owner_of(info.pid)
    with open(root / "server.log", "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "ablations.server", "watch", str(root), str(info.pid), str(start), *map(str, owner)],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # a Ctrl-C or SIGTERM of the command's group must not stop it
        )
    watch = Watch(
        server_pid=info.pid, server_start=start, watchdog_pid=proc.pid, owner_pid=owner[0], owner_start=owner[1]
    )
    (root / WATCH).write_text(json.dumps(asdict(watch)))


def _forget(root: Path, pid: int) -> None:
    """Remove the records of a stopped server (only if they still name it)."""
    with contextlib.suppress(OSError, ValueError):
        if json.loads(_record(root).read_text()).get("pid") == pid:
            _record(root).unlink()
    watch = _read_watch(root)
    if watch is not None and watch.server_pid == pid:
        with contextlib.suppress(OSError):
            (root / WATCH).unlink()


@contextlib.contextmanager
def embedded_server(root: Path, *, host: str = HOST, port: int | None = None) -> Iterator[ServerInfo]:
    """Yield a healthy server for ``root``, the recorded one if alive, else a new one; it is stopped
    when its last user leaves (or dies: its watchdog), unless an owner that started it still lives."""
    root.mkdir(parents=True, exist_ok=True)
    proc: subprocess.Popen | None = None
    with contextlib.ExitStack() as lease:
        with _locked(root):
            lease.enter_context(_lease(root))  # before adopting: a stopper checks leases under this lock
            info = running_server(root)
            if info is None:
                proc, info = start_server(root, host=host, port=port)
                _record(root).write_text(json.dumps(asdict(info)))
            _ensure_watchdog(root, info, started_here=proc is not None)
        start = process_start(info.pid) or 0
        try:
            yield info
        finally:
            lease.close()  # our own lease must not count as a user
            with _locked(root):
                watch = _read_watch(root)
                if watch is None or watch.server_pid != info.pid:
                    watch = Watch(info.pid, start, 0, *owner_of(info.pid)) if proc is None else None
                if alive(info.pid, start) and not in_use(root) and not _owned(watch):
                    if proc is not None:
                        stop_server(proc)
                    else:
                        stop_group(info.pid, start)
                    _forget(root, info.pid)
            if proc is not None and proc.poll() is None and not alive(info.pid, start):
                proc.wait(timeout=5)  # reap it: stopped by another user or the watchdog


def watch(root: Path, *, server_pid: int, server_start: int, owner_pid: int = 0, owner_start: int = 0) -> None:
    """The watchdog's loop: stop the server once nobody holds a lease and its owner (if any) is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    mine = Watch(server_pid, server_start, os.getpid(), owner_pid, owner_start)
    while alive(server_pid, server_start):
        time.sleep(WATCH_POLL_S)
        if not root.is_dir():  # the runs dir was deleted under it: nothing left to serve
            stop_group(server_pid, server_start)
            return
        if _owned(mine) or in_use(root):
            continue
        with _locked(root):
            if alive(server_pid, server_start) and not in_use(root):
                print(
                    f"ablations.server watch: no live user of server pid {server_pid} is left; stopping it", flush=True
                )
                stop_group(server_pid, server_start)
                _forget(root, server_pid)


if __name__ == "__main__":
    if len(sys.argv) < 5 or sys.argv[1] != "watch":
        sys.exit("usage: python -m ablations.server watch ROOT SERVER_PID SERVER_START [OWNER_PID OWNER_START]")
    numbers = [int(a) for a in sys.argv[3:]]
    watch(
        Path(sys.argv[2]),
        server_pid=numbers[0],
        server_start=numbers[1],
        owner_pid=numbers[2] if len(numbers) > 2 else 0,
        owner_start=numbers[3] if len(numbers) > 3 else 0,
    )

"""Where a sweep's trials run: a local Ray, or a cluster that gets this checkout's code shipped to it.

Both the tracking server and the Ray address are checked before any run is created or trial started:
one TCP connect or HTTP request with a short timeout, so that a typo in an address is one clear line
naming the address and what was tried, not minutes of client retries.

On a cluster (``--address`` / ``RAY_ADDRESS``) the driver's checkout travels with the job's runtime
environment: ``working_dir`` is the checkout (so ``tests.toy_steps`` or ``grasping.studies`` import on
any worker) and ``py_modules`` adds the packages under ``platform/`` (``ablations``, ``rates``,
``cellbook``), which are not importable from the checkout's top level. Workers get the tracking URI in
their environment.

A local Ray (no address) listens on loopback only (GCS, raylet, agents, workers): ``ray.init`` alone binds
every interface and advertises the machine's address, so anyone who can reach this machine could attach
a driver and run code in the sweep's workers. A cluster's exposure is the cluster's (README "Run on a
cluster").

While a sweep holds Ray, the workers' lines Ray forwards to the driver come without colour codes where
the driver's output is not a terminal (a file, a pipe, CI), and without one known false alarm
(``quiet_driver_logs``). ``ray.init`` replaces the process's SIGTERM handler with Ray's, which exits
past the command's clean-up: every command that starts Ray (a sweep, the cell service) puts its own back
(``sigterm_kept``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import socket
import sys
import threading
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import ray
from ray._private import ray_constants

from ablations.server import Unreachable

WORKING_DIR_EXCLUDES = [".venv", "runs", ".git", "mlruns", "**/__pycache__", "*.rrd", ".pytest_cache", "*.egg-info"]
CONNECT_TIMEOUT_S = 5.0
RAY_DEFAULT_PORT = 6379
RAY_CLIENT_DEFAULT_PORT = 10001
_LOOPBACK = {"127.0.0.1", "localhost", "::1", ""}
# Ray core logs this at error level for every actor of a Ray Data pool (its constructor gets the operator's
# object refs, and Ray Data gives its actors max_restarts=-1). The operator holds those refs for the pool's
# life, so the restart it warns about works; nothing is wrong and the user can do nothing. The same line
# for any other actor class (one of ours) is still shown.
RAY_DATA_RESTART_FALSE_ALARM = (
    r"core_worker\.cc:\d+: Actor with class name: 'MapWorker\(.*"
    r"has constructor arguments in the object store and max_restarts > 0"
)
log = logging.getLogger(__name__)


@contextlib.contextmanager
def sigterm_kept() -> Iterator[Callable[[], None]]:
    """Yield how to put the caller's SIGTERM handler back after ``ray.init`` replaced it (Ray's exits with
    code 15, or aborts with a stack dump, past the CLI's "interrupted", exit 130, and the caller's clean-up);
    it is put back when the block ends too. A caller with no handler of its own keeps Ray's inside the
    block. Main thread only. Used by every command that starts Ray (a sweep, the cell service)."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    previous = signal.getsignal(signal.SIGTERM)

    def after_ray_init() -> None:
        if callable(previous):
            signal.signal(signal.SIGTERM, previous)

    try:
        yield after_ray_init
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def init_local_ray(**init_kwargs: Any) -> Any:
    """``ray.init(address="local", **init_kwargs)`` with every Ray process bound to loopback.

    Ray 2.61 binds its servers to every interface unless the node's IP is loopback, and for a new local
    node resolves even ``_node_ip_address="127.0.0.1"`` to the machine's outward address. It keeps loopback
    only where multi-node clusters are off (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read once at import),
    so that switch is off while this node starts, and only then: a local sweep never takes other nodes,
    and a later ``ray.init(address=...)`` or ``ray start`` from this process is unaffected.
    """
    previous = getattr(ray_constants, "ENABLE_RAY_CLUSTER", True)
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        context = ray.init(address="local", **init_kwargs)
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = previous
    node_ip = context.address_info.get("node_ip_address")
    if node_ip not in _LOOPBACK and node_ip != "::ffff:127.0.0.1":  # a Ray that moved the switch: say so, run on
        log.warning(
            "the local Ray listens on %s, not only loopback: this Ray version ignores "
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0",
            node_ip,
        )
    return context


def _is_terminal() -> bool:
    return all(getattr(stream, "isatty", lambda: False)() for stream in (sys.stdout, sys.stderr))


@contextlib.contextmanager
def quiet_driver_logs() -> Iterator[None]:
    """While Ray runs: forwarded worker lines without ANSI codes off a terminal, and without the false alarm.

    Ray colours each forwarded line's ``(stage pid=...)`` prefix unless ``RAY_COLOR_PREFIX=0`` (read per
    line, so set here); a user's own ``RAY_COLOR_PREFIX`` wins. Ray reads its skip pattern
    (``RAY_DEDUP_LOGS_SKIP_REGEX``) and builds its deduplicators when ``ray`` is imported, before any sweep,
    so the pattern is added to those deduplicators here, beside the user's own; the ``[repeated Nx]`` note
    they add is coloured unconditionally, so off a terminal it is plain. Everything is put back after.
    """
    try:
        from ray._private import ray_logging
    except ImportError:  # a Ray without these internals: its output stays as it is
        ray_logging = None
    saved_env = os.environ.get("RAY_COLOR_PREFIX")
    dedups = [getattr(ray_logging, name, None) for name in ("stdout_deduplicator", "stderr_deduplicator")]
    dedups = [d for d in dedups if d is not None and hasattr(d, "skip_re")]
    saved_skips = [d.skip_re for d in dedups]
    saved_color = getattr(ray_logging, "_color", None)
    plain = not _is_terminal()
    if plain and saved_env is None:
        os.environ["RAY_COLOR_PREFIX"] = "0"
    for d, skip in zip(dedups, saved_skips, strict=True):
        d.skip_re = re.compile(
            RAY_DATA_RESTART_FALSE_ALARM if skip is None else f"(?:{skip.pattern})|(?:{RAY_DATA_RESTART_FALSE_ALARM})"
        )
    if plain and saved_color is not None:
        ray_logging._color = str
    try:
        yield
    finally:
        if saved_env is None:
            os.environ.pop("RAY_COLOR_PREFIX", None)
        for d, skip in zip(dedups, saved_skips, strict=True):
            d.skip_re = skip
        if saved_color is not None:
            ray_logging._color = saved_color


def _host(uri_or_address: str) -> str:
    if "://" not in uri_or_address:
        uri_or_address = f"x://{uri_or_address}"
    return urllib.parse.urlparse(uri_or_address).hostname or ""


def check_tracking(uri: str, *, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise ``Unreachable`` unless the tracking server at an http(s) ``uri`` answers ``/health``."""
    if urllib.parse.urlparse(uri).scheme not in ("http", "https"):
        return  # a local store (file:, sqlite:, postgresql:) has no server to ask
    url = f"{uri.rstrip('/')}/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            if r.status == 200:
                return
            problem = f"HTTP {r.status}"
    except urllib.error.HTTPError as e:
        problem = f"HTTP {e.code} {e.reason}"
    except (urllib.error.URLError, OSError, ValueError) as e:
        problem = str(getattr(e, "reason", e))
    raise Unreachable(
        f"tracking server {uri} is unreachable: tried GET {url} (timeout {timeout_s:g} s): {problem}. "
        "Check --tracking-uri / MLFLOW_TRACKING_URI; nothing was started"
    )


def check_ray_address(address: str | None, *, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise ``Unreachable`` unless a TCP connection to the Ray head at ``address`` opens."""
    if address in (None, "", "auto", "local"):
        return  # resolved by ray.init itself, whose ConnectionError ray_runtime rewords
    client = address.startswith("ray://")
    parsed = urllib.parse.urlparse(address if "://" in address else f"x://{address}")
    host = parsed.hostname or ""
    port = parsed.port or (RAY_CLIENT_DEFAULT_PORT if client else RAY_DEFAULT_PORT)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return
    except OSError as e:
        problem = e.strerror or str(e) or type(e).__name__
    raise Unreachable(
        f"Ray cluster {address} is unreachable: tried a TCP connection to {host}:{port} "
        f"(timeout {timeout_s:g} s): {problem}. Check --address / RAY_ADDRESS; no trial was started"
    )


def _worker_env(tracking_uri: str) -> dict[str, str]:
    return {
        "MLFLOW_TRACKING_URI": tracking_uri,
        "RAY_USAGE_STATS_ENABLED": "0",
        "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT": "true",
        "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false",
    }


def shipped_runtime_env(*, project_root: Path, tracking_uri: str) -> dict[str, object]:
    """The runtime environment a cluster job gets: this checkout, the platform, the tracking URI."""
    import ablations

    # The platform's packages (ablations, rates, cellbook) live in platform/, not at the checkout's top
    # level; each goes along, or a worker imports whatever copy its image installed (grasping imports rates).
    platform = Path(ablations.__file__).parent.parent
    packages = sorted(str(d) for d in platform.iterdir() if (d / "__init__.py").is_file())
    return {
        "working_dir": str(project_root),
        "excludes": WORKING_DIR_EXCLUDES,
        "py_modules": packages,
        "env_vars": _worker_env(tracking_uri),
    }


@contextlib.contextmanager
def ray_runtime(*, address: str | None, tracking_uri: str, project_root: Path) -> Iterator[bool]:
    """Use the running Ray, or start a local one, or connect to ``address``.

    Yields True for a local Ray started here: its resources are fixed, so a stage no node can host is an
    error. On a cluster (or a Ray someone else started) nodes may still join, so the sweep waits.
    """
    if ray.is_initialized():
        yield False
        return
    # Quiet from before ray.init to after ray.shutdown, which prints the lines Ray still holds.
    with quiet_driver_logs():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        address = address or os.environ.get("RAY_ADDRESS") or None
        if address in (None, "local"):
            # Local workers inherit the driver's environment; no runtime_env needed (it costs startup).
            os.environ.update({k: v for k, v in _worker_env(tracking_uri).items() if k not in os.environ})
            init_local_ray(num_cpus=os.cpu_count(), include_dashboard=False, logging_level="WARNING")
        else:
            if _host(tracking_uri) in _LOOPBACK and _host(address) not in _LOOPBACK | {"auto"}:
                raise Unreachable(
                    f"Ray cluster {address} cannot reach the tracking server {tracking_uri} on loopback; "
                    "pass --tracking-uri (or MLFLOW_TRACKING_URI) with a server the cluster can reach"
                )
            check_ray_address(address)
            try:
                ray.init(
                    address=address,
                    logging_level="WARNING",
                    runtime_env=shipped_runtime_env(project_root=project_root, tracking_uri=tracking_uri),
                )
            except ConnectionError as e:
                raise Unreachable(f"Ray cluster {address}: ray.init could not connect: {e}") from e
        try:
            yield address in (None, "local")
        finally:
            ray.shutdown()


def alive_nodes() -> list[dict[str, float]]:
    """The resources of every alive node of the connected Ray."""
    return [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]


def infeasible(needs: Mapping[str, Mapping[str, float]]) -> list[str]:
    """Of ``needs`` (what, e.g. "stage 'x'" -> its resources), those no alive Ray node can host, one line each."""
    nodes = alive_nodes()
    problems = []
    for what, need in needs.items():
        if not any(all(node.get(k, 0) >= v for k, v in need.items()) for node in nodes):
            have = [
                {k: v for k, v in node.items() if not k.startswith("node:") and "memory" not in k} for node in nodes
            ]
            problems.append(f"{what} needs {dict(need)}; no Ray node has that (nodes: {have})")
    return problems


def needs_of(*, cpus: float, gpus: float, custom: Mapping[str, float]) -> dict[str, float]:
    """A reservation as a Ray resource dict (only what is asked for)."""
    need = {"CPU": cpus, **dict(custom)}
    if gpus:
        need["GPU"] = gpus
    return {k: v for k, v in need.items() if v > 0}

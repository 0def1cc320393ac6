"""Episode recordings: ``.rrd`` files a trial logged under ``episodes/``, found, fetched and replayed.

A step logs a rerun recording with ``ctx.log_episode(path)``; ``ablations replay RUN`` downloads one
through the tracking server into ``<runs>/cache/<run>/episodes/`` and opens it in the rerun viewer
(native when there is a display, else the web viewer bound to loopback).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from ablations.track import EPISODES_DIR, quiet_mlflow


DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


class ReplayError(LookupError):
    """No such run, or the run has no such episode."""


def list_episodes(*, tracking_uri: str, run_id: str) -> list[str]:
    """Artifact paths of the run's ``episodes/*.rrd``, sorted; ``ReplayError`` if the run is unknown."""
    quiet_mlflow()
    client = MlflowClient(tracking_uri=tracking_uri)
    try:
        client.get_run(run_id)
    except MlflowException as e:
        raise ReplayError(f"no run {run_id!r} on {tracking_uri} ({e.error_code})") from None
    found: list[str] = []
    pending = [EPISODES_DIR]
    while pending:
        for info in client.list_artifacts(run_id, pending.pop()):
            if info.is_dir:
                pending.append(info.path)
            elif info.path.endswith(".rrd"):
                found.append(info.path)
    return sorted(found)


def fetch_episode(*, tracking_uri: str, run_id: str, index: int, cache_root: Path) -> Path:
    """Download the ``index``-th (0-based, sorted by path) episode of ``run_id``; cached by run and path."""
    episodes = list_episodes(tracking_uri=tracking_uri, run_id=run_id)
    if not episodes:
        raise ReplayError(f"run {run_id} logged no episodes (no {EPISODES_DIR}/*.rrd artifacts)")
    if not 0 <= index < len(episodes):
        raise ReplayError(f"--episode {index}: run {run_id} has {len(episodes)} episodes (0..{len(episodes) - 1})")
    rel = episodes[index]
    target = cache_root / run_id / rel
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".partial-") as tmp:
        local = MlflowClient(tracking_uri=tracking_uri).download_artifacts(run_id, rel, tmp)
        os.replace(local, target)
    return target


def rerun_executable() -> str:
    """The ``rerun`` CLI next to this interpreter (the venv's), else the one on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file():
        return str(beside)
    found = shutil.which("rerun")
    if not found:
        raise ReplayError("the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@dataclass(frozen=True)
class ViewerLaunch:
    """How a recording is shown: the command, and the address to open for the web viewer."""

    command: list[str]
    url: str | None


def viewer_launch(
    path: Path, *, web: bool, port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT,
    also: Sequence[Path] = (),
) -> ViewerLaunch:
    """Native ``rerun FILE``, or the web viewer on 127.0.0.1:``port`` streaming from ``grpc_port``;
    ``also``: more files opened with it (a blueprint ``.rbl`` that lays the recording out)."""
    exe = rerun_executable()
    files = [str(path), *(str(p) for p in also)]
    if not web:
        return ViewerLaunch([exe, *files], None)
    # rerun binds 0.0.0.0 unless told otherwise; its web viewer connects to the gRPC proxy it hosts.
    command = [
        exe, "--web-viewer", "--bind", "127.0.0.1",
        "--web-viewer-port", str(port), "--port", str(grpc_port), *files,
    ]  # fmt: skip
    proxy = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return ViewerLaunch(command, f"http://127.0.0.1:{port}/?url={proxy}")


def verify_rrd(path: Path) -> None:
    """Check a recording with ``rerun rrd verify`` (no viewer); ``ValueError`` if it is not valid."""
    out = subprocess.run([rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise ValueError(f"{path} is not a valid rerun recording: {out.stderr.strip() or out.stdout.strip()}")

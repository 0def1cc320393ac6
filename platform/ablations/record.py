"""Episode recordings: ``.rrd`` files a trial logged under ``episodes/``, found, fetched and replayed.

A step logs a rerun recording with ``ctx.log_episode(path)``; ``ablations replay RUN`` downloads one
through the tracking server into ``<runs>/cache/<run>/episodes/`` and opens it in the rerun viewer
(native when there is a display, else the web viewer bound to loopback). A recording carries its own
layout (its default blueprint), so the file is all the viewer needs.

A run's episodes come in its order: the models its ``models`` param names (an evaluation's), in that
order, each model's episodes by path; the rest by path. A recording may say what it is in its recording
property ``episode`` (``model``, ``episode``, ``picks``, ``successes``), which ``describe_episodes``
reads back for ``ablations replay RUN --list``; ``compare_episodes`` merges a few of them side by side.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from ablations.rrdfile import recording_property, side_by_side
from ablations.track import EPISODES_DIR, quiet_mlflow

EPISODE_PROPERTY = "episode"
"""The recording property an episode recording describes itself in (``grasping.recording_layout``)."""
ORDER_PARAM = "models"
"""The run param (a JSON list of names) whose order a run's episodes follow: an evaluation's models."""

DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


class ReplayError(LookupError):
    """No such run, or the run has no such episode."""


def _client(*, tracking_uri: str, run_id: str) -> tuple[MlflowClient, Any]:
    """The client and the run; ``ReplayError`` if the run is unknown."""
    quiet_mlflow()
    client = MlflowClient(tracking_uri=tracking_uri)
    try:
        return client, client.get_run(run_id)
    except MlflowException as e:
        raise ReplayError(f"no run {run_id!r} on {tracking_uri} ({e.error_code})") from None


def _named_order(params: dict[str, str]) -> list[str]:
    try:
        names = json.loads(params.get(ORDER_PARAM, "[]"))
    except json.JSONDecodeError:
        return []
    return [str(n) for n in names] if isinstance(names, list) else []


def _rank(stem: str, names: Sequence[str]) -> int:
    """Position of the longest name in ``names`` that ``stem`` is or starts with (then a non-alphanumeric
    character: ``teacher-episode000``, ``teacher:label_fraction:0.1-episode000``); ``len(names)`` if none."""
    best, length = len(names), -1
    for i, name in enumerate(names):
        rest = stem[len(name) :]
        if stem.startswith(name) and (not rest or not rest[0].isalnum()) and len(name) > length:
            best, length = i, len(name)
    return best


def _ordered(client: MlflowClient, run: Any) -> list[str]:
    found: list[str] = []
    pending = [EPISODES_DIR]
    while pending:
        for info in client.list_artifacts(run.info.run_id, pending.pop()):
            if info.is_dir:
                pending.append(info.path)
            elif info.path.endswith(".rrd"):
                found.append(info.path)
    names = _named_order(run.data.params)
    return sorted(found, key=lambda p: (_rank(PurePosixPath(p).stem, names), p))


def list_episodes(*, tracking_uri: str, run_id: str) -> list[str]:
    """Artifact paths of the run's ``episodes/*.rrd`` in the run's order (see the module docstring);
    ``ReplayError`` if the run is unknown."""
    return _ordered(*_client(tracking_uri=tracking_uri, run_id=run_id))


def _download(*, tracking_uri: str, run_id: str, rel: str, cache_root: Path) -> Path:
    """The artifact ``rel`` of ``run_id`` under ``cache_root/run_id/rel``: cached (recordings never change)."""
    target = cache_root / run_id / rel
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".partial-") as tmp:
        local = MlflowClient(tracking_uri=tracking_uri).download_artifacts(run_id, rel, tmp)
        os.replace(local, target)
    return target


def _pick(episodes: Sequence[str], *, run_id: str, index: int, option: str = "--episode") -> str:
    if not episodes:
        raise ReplayError(f"run {run_id} logged no episodes (no {EPISODES_DIR}/*.rrd artifacts)")
    if not 0 <= index < len(episodes):
        raise ReplayError(f"{option} {index}: run {run_id} has {len(episodes)} episodes (0..{len(episodes) - 1})")
    return episodes[index]


def fetch_episode(*, tracking_uri: str, run_id: str, index: int, cache_root: Path) -> Path:
    """Download the ``index``-th (0-based, in the run's order) episode of ``run_id``; cached by run and path."""
    rel = _pick(list_episodes(tracking_uri=tracking_uri, run_id=run_id), run_id=run_id, index=index)
    return _download(tracking_uri=tracking_uri, run_id=run_id, rel=rel, cache_root=cache_root)


@dataclass(frozen=True)
class Episode:
    """One recording of a run, as ``--list`` shows it; ``None`` where the recording does not say."""

    index: int
    """Its position in the run's order: what ``--episode`` and ``--compare`` take."""
    artifact: str
    path: Path
    model: str
    """The recording's own ``model``, else its file's stem."""
    rank: int
    """The position of its model in the run's ``models`` param (their count if it has none)."""
    number: int | None
    picks: int | None
    successes: int | None

    @property
    def label(self) -> str:
        return self.model if self.number is None else f"{self.model} episode {self.number}"


def describe_episodes(*, tracking_uri: str, run_id: str, cache_root: Path) -> list[Episode]:
    """Every episode of the run, in its order, downloaded (cached) and read for what it says of itself."""
    client, run = _client(tracking_uri=tracking_uri, run_id=run_id)
    names = _named_order(run.data.params)
    out = []
    for i, rel in enumerate(_ordered(client, run)):
        path = _download(tracking_uri=tracking_uri, run_id=run_id, rel=rel, cache_root=cache_root)
        try:
            said = recording_property(path, name=EPISODE_PROPERTY)
        except ValueError as e:
            raise ReplayError(f"run {run_id}, {rel}: {e}") from None
        stem = PurePosixPath(rel).stem
        out.append(
            Episode(
                index=i,
                artifact=rel,
                path=path,
                model=str(said.get("model", stem)),
                rank=_rank(stem, names),
                number=_int(said.get("episode")),
                picks=_int(said.get("picks")),
                successes=_int(said.get("successes")),
            )
        )
    return out


def format_episodes(episodes: Sequence[Episode]) -> str:
    """The ``--list`` table: one line per episode, columns aligned, ``-`` where a recording does not say."""
    head = ("#", "model", "episode", "picks", "successes", "file")
    rows = [head] + [
        tuple(
            "-" if v is None else str(v)
            for v in (e.index, e.model, e.number, e.picks, e.successes, PurePosixPath(e.artifact).name)
        )
        for e in episodes
    ]
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def _int(value: Any) -> int | None:
    return None if value is None else int(value)


def default_pair(episodes: Sequence[Episode]) -> list[Episode]:
    """The first episode, and one of another model to set beside it: of the next model the run names
    (a student beside its teacher) where there is one, on the same episode number where it has it."""
    if not episodes:
        raise ReplayError("no episodes to compare")
    first = episodes[0]
    others = [e for e in episodes[1:] if e.model != first.model]
    if not others:
        raise ReplayError(f"--compare: every episode of the run is {first.model!r}'s; name two with --compare I J")
    ranked = sorted(others, key=lambda e: (e.rank == first.rank, e.number != first.number, e.index))
    return [first, ranked[0]]


def compare_episodes(*, tracking_uri: str, run_id: str, rows: Sequence[int], cache_root: Path) -> Path:
    """The episodes ``rows`` of the run (positions in its order; none: ``default_pair``) merged into one
    recording side by side on one timeline, under ``cache_root/run_id/compare/``; returns its path."""
    episodes = describe_episodes(tracking_uri=tracking_uri, run_id=run_id, cache_root=cache_root)
    for i in rows:  # refuses a row the run does not have, before anything is merged
        _pick([e.artifact for e in episodes], run_id=run_id, index=i, option="--compare")
    if rows:
        chosen = [episodes[i] for i in rows]
    else:
        chosen = default_pair(episodes)
    if len(chosen) < 2:
        raise ReplayError(f"--compare {' '.join(map(str, rows))}: name two or more episodes (see --list)")
    labels = [e.label if [c.label for c in chosen].count(e.label) == 1 else f"{e.label} #{e.index}" for e in chosen]
    out = cache_root / run_id / "compare" / ("--".join(PurePosixPath(e.artifact).stem for e in chosen) + ".rrd")
    try:
        return side_by_side([(label, e.path) for label, e in zip(labels, chosen)], out=out)
    except ValueError as e:
        raise ReplayError(f"--compare: {e}") from None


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
    path: Path, *, web: bool, port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT
) -> ViewerLaunch:
    """Native ``rerun FILE``, or the web viewer on 127.0.0.1:``port`` streaming from ``grpc_port``; the
    recording's own blueprint lays it out."""
    exe = rerun_executable()
    files = [str(path)]
    if not web:
        return ViewerLaunch([exe, *files], None)
    # rerun binds 0.0.0.0 unless told otherwise; its web viewer connects to the gRPC proxy it hosts.
    command = [
        exe,
        "--web-viewer",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(port),
        "--port",
        str(grpc_port),
        *files,
    ]
    proxy = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return ViewerLaunch(command, f"http://127.0.0.1:{port}/?url={proxy}")


def verify_rrd(path: Path) -> None:
    """Check a recording with ``rerun rrd verify`` (no viewer); ``ValueError`` if it is not valid."""
    out = subprocess.run([rerun_executable(), "rrd", "verify", str(path)], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise ValueError(f"{path} is not a valid rerun recording: {out.stderr.strip() or out.stdout.strip()}")

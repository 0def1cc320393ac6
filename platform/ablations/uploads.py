"""Artifact uploads that fail at once, with the server's reason, and the digests of what was uploaded.

MLflow's artifact client retries an HTTP 500 for minutes, though its artifact proxy answers 500 when its
store refuses the write (read-only, full, no permission), which no retry mends. ``guard_uploads`` makes
every upload of the process fail at once instead, raising ``ArtifactRejected`` with the reason (from the
embedded server's log where it is on this machine), and digests each file it stored, which
``ablations.manifest`` reads back (``uploaded_digests``) to verify a run's artifacts.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading
import time
import urllib.parse
from pathlib import Path
from typing import Any

from ablations.server import ServerError

UPLOAD_RETRY_CODES = frozenset({408, 429, 502, 503, 504})
"""What an artifact upload retries. Not 500: MLflow's artifact proxy answers 500 when its store refuses
the write (read-only, full, no permission), which no retry mends; the client's default retries of it
(seven, with backoff: about four minutes a file) only delay the failure and hide its cause."""
REASON_WAIT_S = 2.0
"""How long to wait for the server's log to show why: it logs the traceback after answering."""
SERVER_RECORD, SERVER_LOG = "server.json", "server.log"  # what ablations.server keeps in a runs root
_ARTIFACTS_ROUTE = "/mlflow-artifacts/artifacts/"
_EXCEPTION_LINE = re.compile(r"^[\w.]*(Error|Exception): .+$", re.MULTILINE)
_server_logs: dict[str, Path] = {}
_guard_lock = threading.Lock()
_RUN_ARTIFACT = re.compile(r"/([0-9a-f]{32})/artifacts/(.+)$")  # MLflow's <run id>/artifacts/<path>
_uploaded: dict[str, dict[str, str]] = {}
"""Run id -> artifact path -> SHA-256 of what this process uploaded there (``ablations.manifest``)."""


class ArtifactRejected(ServerError):
    """The tracking server refused to store an artifact; the message says which, and why where known."""


def _base(url: str) -> str:
    parts = urllib.parse.urlparse(url)
    return f"{parts.scheme}://{parts.netloc}"


def _server_log(tracking_uri: str, runs_root: Path) -> Path | None:
    """The log of the embedded server behind ``tracking_uri``, if ``runs_root`` holds it (same machine)."""
    try:
        info = json.loads((runs_root / SERVER_RECORD).read_text())
        served = f"{info['host']}:{info['port']}"
    except (OSError, ValueError, KeyError, TypeError):
        return None
    log = runs_root / SERVER_LOG
    return log if served == urllib.parse.urlparse(tracking_uri).netloc and log.is_file() else None


def _size(path: Path | None) -> int:
    try:
        return path.stat().st_size if path is not None else 0
    except OSError:
        return 0


def _logged_reason(log: Path, offset: int) -> str | None:
    """The last exception line the server logged after ``offset`` (waiting up to ``REASON_WAIT_S``)."""
    deadline = time.monotonic() + REASON_WAIT_S
    while True:
        try:
            with open(log, "rb") as f:
                f.seek(offset if offset <= log.stat().st_size else 0)
                text = f.read(1 << 20).decode(errors="replace")
            lines = [m.group(0) for m in _EXCEPTION_LINE.finditer(text)]
        except OSError:
            return None
        if lines or time.monotonic() > deadline:
            return lines[-1].strip() if lines else None
        time.sleep(0.05)


def _rejection(host: str, endpoint: str, response: Any, log: Path | None, offset: int) -> str:
    what = host.split(_ARTIFACTS_ROUTE, 1)[-1].rstrip("/") + endpoint if _ARTIFACTS_ROUTE in host else endpoint
    status = f"HTTP {response.status_code} {response.reason}"
    text = f"the tracking server {_base(host)} refused to store artifact {what} ({status})"
    body = (response.text or "").strip()
    if body and body != response.reason:
        text += f": {body[:500]}"
    reason = _logged_reason(log, offset) if log is not None else None
    return text + (f"; its log {log} says: {reason}" if reason else "; the cause is in the tracking server's log")


def _record_upload(url: str, local_file: Any) -> None:
    """Remember the digest of a file just stored at ``url``, if it is a run's artifact."""
    found = _RUN_ARTIFACT.search(urllib.parse.unquote(urllib.parse.urlparse(url).path))
    if found is None or not isinstance(local_file, str | os.PathLike):
        return
    h = hashlib.sha256()
    with open(local_file, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    with _guard_lock:
        _uploaded.setdefault(found.group(1), {})[found.group(2)] = h.hexdigest()


def uploaded_digests(run_id: str) -> dict[str, str]:
    """Artifact path -> SHA-256 of each file this process uploaded to run ``run_id``, forgotten once read."""
    with _guard_lock:
        return _uploaded.pop(run_id, {})


def guard_uploads(*, tracking_uri: str, runs_root: Path | None = None) -> None:
    """Make every artifact upload of this process fail at once, with the server's reason, on a 500.

    MLflow's artifact client has no per-call retry setting, so its module's ``http_request`` is wrapped
    (once per process) to upload without retrying 500 and to raise ``ArtifactRejected`` then; each file
    it stores is digested on the way (``uploaded_digests``). The
    server answers only "Internal Server Error": with ``runs_root`` (the embedded server's, on this
    machine) the reason is read from its log. Other requests keep MLflow's retries.
    """
    from mlflow.store.artifact import http_artifact_repo

    if runs_root is not None and (log := _server_log(tracking_uri, Path(runs_root))) is not None:
        _server_logs[_base(tracking_uri)] = log
    with _guard_lock:
        original = getattr(http_artifact_repo, "http_request", None)
        if original is None or getattr(original, "ablations_guard", False):
            return  # None: an MLflow that moved it; uploads then keep its own retries

        def http_request(host_creds: Any, endpoint: str, method: str, *args: Any, **kwargs: Any) -> Any:
            if method != "PUT":
                return original(host_creds, endpoint, method, *args, **kwargs)
            kwargs.setdefault("retry_codes", UPLOAD_RETRY_CODES)
            log = _server_logs.get(_base(host_creds.host))
            offset = _size(log)
            response = original(host_creds, endpoint, method, *args, **kwargs)
            if response.status_code >= 500:
                raise ArtifactRejected(_rejection(host_creds.host, endpoint, response, log, offset))
            if response.status_code < 300:  # what was stored, digested for the run's manifest
                _record_upload(host_creds.host + endpoint, getattr(kwargs.get("data"), "name", None))
            return response

        http_request.ablations_guard = True  # type: ignore[attr-defined]
        http_artifact_repo.http_request = http_request

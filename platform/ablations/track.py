"""MLflow bookkeeping of sweeps: one parent run per sweep, one child run per trial, found by tags.

Everything goes through ``MlflowClient(tracking_uri=...)`` against a tracking server (the embedded one
or a cluster's), never a local store, so that the driver and any number of Ray workers can write at
once. A trial's identity is its content key (tag ``ablations.trial_key``): a FINISHED run with that key
is a result that can be reused, if it passes ``ablations.reuse``'s checks (a platform experiment, the
artifacts verify against the digests logged at finish). The driver owns each run's lifecycle (create,
``result.json``, terminal status); workers only log params, metrics and artifacts into it.

An artifact the server refuses to store (a read-only or full store: HTTP 500) fails at once with the
server's reason (``guard_uploads``); the driver then keeps a trial's error in the run's description and a
local file, and still ends every run, so no run stays RUNNING because its store broke.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mlflow import MlflowClient
from mlflow.entities import Experiment, Metric, Param, Run, RunTag, ViewType
from mlflow.exceptions import MlflowException

from ablations.server import ServerError

TAG_SWEEP = "ablations.sweep"
TAG_ROLE = "ablations.role"
TAG_SPEC = "ablations.spec_hash"
TAG_SCALE = "ablations.scale"
TAG_GIT = "ablations.git_commit"
TAG_GIT_DIRTY = "ablations.git_dirty"
TAG_STAGE = "ablations.stage"
TAG_KEY = "ablations.trial_key"
TAG_UPSTREAM = "ablations.upstream"
TAG_UPSTREAM_RUNS = "ablations.upstream_runs"
TAG_LABELS = "ablations.labels"
TAG_EPISODES = "ablations.episodes"
TAG_SKIPPED = "ablations.skipped_because"
TAG_ERROR = "ablations.error"
TAG_SUMMARY = "ablations.summary_stages"
TAG_OPENED = "ablations.last_opened_ms"
TAG_STEP_STARTED = "ablations.step_started_ms"
"""When the worker began the step: a run's own start is its launch, which may queue for CPUs first."""
STEP_SECONDS = "step_seconds"
"""Metric: seconds the step itself took in its worker (a run's duration also counts its wait for CPUs)."""
TAG_DRIVER = "ablations.driver"
"""The driver that created a trial run (``ablations.sweeplock.DriverId``): who may mark it KILLED."""
TAG_PLATFORM = "ablations.experiment"
"""Experiment tag: a sweep of this platform made (or opened) it, so its trial runs may be reused."""
TAG_ERROR_FILE = "ablations.error_file"
"""Where the driver kept a trial's error when the server refused its ``error.txt`` (a local path)."""
MLFLOW_PARENT = "mlflow.parentRunId"
MLFLOW_GIT = "mlflow.source.git.commit"
MLFLOW_NOTE = "mlflow.note.content"
"""A run's description in the MLflow UI."""
EXPERIMENT_KIND_TAG, EXPERIMENT_KIND = "mlflow.experimentKind", "custom_model_development"
"""The experiment tag MLflow 3's UI reads to open an experiment in its classic ML view (runs, params,
metrics, charts) rather than its GenAI one (traces, judges); the value its own "machine learning" choice sets."""
RESULT_ARTIFACT = "result.json"
ERROR_ARTIFACT = "error.txt"
TRIALS_ARTIFACT = "trials.json"
EPISODES_DIR = "episodes"
_PARAM_MAX = 6000
_TAG_MAX = 8000  # MLflow's limit on a tag's value
_BATCH = 100

# Statuses of a trial as the platform sees them (MLflow's are FINISHED/FAILED/KILLED/RUNNING).
FINISHED, REUSED, FAILED, SKIPPED, RUNNING, PENDING = "finished", "reused", "failed", "skipped", "running", "pending"


def quiet_mlflow() -> None:
    """Keep MLflow from printing run URLs and download progress bars into the sweep's display."""
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")


# ---------------------------------------------------------------------- refused artifact uploads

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
    text = f"the tracking server {_base(host)} refused to store artifact {what} (HTTP {response.status_code} {response.reason})"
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


def _tail(text: str, limit: int = _TAG_MAX) -> str:
    """The end of ``text`` within a tag's limit: a traceback's last lines say what went wrong."""
    return text if len(text) <= limit else "…" + text[-(limit - 1) :]


def flatten(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested mappings -> dotted keys; values as MLflow param strings (JSON for lists)."""
    out: dict[str, str] = {}
    for k, v in params.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, prefix=f"{name}."))
        else:
            text = v if isinstance(v, str) else json.dumps(v)
            out[name] = text if len(text) <= _PARAM_MAX else text[: _PARAM_MAX - 1] + "…"
    return out


def log_params(client: MlflowClient, run_id: str, params: Mapping[str, Any]) -> None:
    items = [Param(k, v) for k, v in flatten(params).items()]
    for i in range(0, len(items), _BATCH):
        client.log_batch(run_id, params=items[i : i + _BATCH])


def log_metrics(client: MlflowClient, run_id: str, metrics: Mapping[str, float], step: int | None = None) -> None:
    now = int(time.time() * 1000)
    items = [Metric(k, float(v), now, step or 0) for k, v in metrics.items()]
    for i in range(0, len(items), _BATCH):
        client.log_batch(run_id, metrics=items[i : i + _BATCH])


def log_result(client: MlflowClient, run_id: str, result: Mapping[str, Any]) -> None:
    """A step's result as the run's ``result.json`` (key order kept: the summary table's column order)."""
    client.log_text(run_id, json.dumps(result, indent=1), RESULT_ARTIFACT)


@dataclass
class TrialRecord:
    """A trial as the sweep (or ``ablations runs``) knows it: where it ran and what it returned."""

    key: str
    stage: str
    name: str
    labels: Mapping[str, Any]
    status: str = PENDING
    run_id: str | None = None
    result: Mapping[str, Any] | None = None
    episodes: int = 0
    error: str | None = None
    skipped_because: str | None = None
    duration_s: float | None = None
    """Seconds from launch to end, as the driver saw them (a wait for CPUs included)."""
    step_s: float | None = None
    """Seconds the step itself took in its worker."""
    error_file: str | None = None
    """Where the error was kept when the server refused ``error.txt`` (None: it is the run's artifact)."""

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "stage": self.stage,
            "name": self.name,
            "labels": dict(self.labels),
            "status": self.status,
            "run_id": self.run_id,
            "episodes": self.episodes,
        }


class Tracker:
    """The sweep driver's view of the tracking server."""

    def __init__(self, tracking_uri: str, *, local_dir: Path | None = None) -> None:
        """``local_dir``: where a trial's error goes when the server refuses its ``error.txt``."""
        quiet_mlflow()
        guard_uploads(tracking_uri=tracking_uri, runs_root=local_dir)
        self.uri = tracking_uri
        self.client = MlflowClient(tracking_uri=tracking_uri)
        self.local_dir = local_dir
        self.upload_error: str | None = None
        """The first upload of this tracker the server refused: the sweep's one message about its store."""

    # ------------------------------------------------------------------ experiments and parent runs

    def experiment_id(self, name: str, *, create: bool = True) -> str | None:
        """The experiment ``name`` (restored if deleted), made if missing with ``create``; a sweep's opens
        in MLflow's classic ML view (an experiment made before that, once a sweep opens it again; a kind
        someone chose in the UI is left as it is) and is tagged as the platform's (``TAG_PLATFORM``)."""
        exp = self.client.get_experiment_by_name(name)
        if exp is not None:
            if exp.lifecycle_stage == "deleted":
                self.client.restore_experiment(exp.experiment_id)
            if create and EXPERIMENT_KIND_TAG not in exp.tags:
                self.client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
            if create and TAG_PLATFORM not in exp.tags:
                self.client.set_experiment_tag(exp.experiment_id, TAG_PLATFORM, "sweep")
            return exp.experiment_id
        tags = {EXPERIMENT_KIND_TAG: EXPERIMENT_KIND, TAG_PLATFORM: "sweep"}
        return self.client.create_experiment(name, tags=tags) if create else None

    def parents(self, sweep: str, experiment_id: str) -> list[Run]:
        """Parent runs of ``sweep``, most recently opened first."""
        runs = self.client.search_runs(
            [experiment_id],
            filter_string=f"tags.`{TAG_SWEEP}` = '{_q(sweep)}' and tags.`{TAG_ROLE}` = 'sweep'",
            max_results=1000,
        )
        return sorted(runs, key=lambda r: int(r.data.tags.get(TAG_OPENED, r.info.start_time or 0)), reverse=True)

    def open_parent(
        self, *, experiment_id: str, sweep: str, spec_hash: str, tags: Mapping[str, str]
    ) -> tuple[str, bool]:
        """The parent run of this exact sweep (same name and plan hash), reopened; or a new one."""
        found = [r for r in self.parents(sweep, experiment_id) if r.data.tags.get(TAG_SPEC) == spec_hash]
        opened = {TAG_OPENED: str(int(time.time() * 1000))}
        if found:
            run_id = found[0].info.run_id
            self.client.update_run(run_id, status="RUNNING")
            self._set_tags(run_id, {**tags, **opened})
            return run_id, True
        all_tags = {TAG_SWEEP: sweep, TAG_ROLE: "sweep", TAG_SPEC: spec_hash, **tags, **opened}
        run = self.client.create_run(experiment_id, tags=all_tags, run_name=sweep)
        return run.info.run_id, False

    def write_trials(self, run_id: str, records: Iterable[TrialRecord]) -> None:
        """The sweep's trial list on its parent run: written when the sweep opens (reused trials with
        their runs, the rest to come) and again when it closes, so a report of a running sweep sees
        every trial, its new runs found among the children by key (``listed_trials``)."""
        self.client.log_text(run_id, json.dumps([r.to_json() for r in records], indent=1), TRIALS_ARTIFACT)

    def close_parent(self, run_id: str, *, status: str, records: Iterable[TrialRecord]) -> None:
        """The final trial list and counts, then the status: FAILED if the list could not be stored."""
        records = list(records)
        try:
            self.write_trials(run_id, records)
        except Exception as e:  # noqa: BLE001 - a broken store must not leave the parent RUNNING
            self._refused(e)
            self._set_tags(run_id, {TAG_ERROR: _tail(f"{TRIALS_ARTIFACT} could not be stored: {e}")})
            status = "FAILED" if status == "FINISHED" else status
        counts: dict[str, float] = {}
        for r in records:
            counts[f"trials_{r.status}"] = counts.get(f"trials_{r.status}", 0) + 1
        counts["trials_total"] = len(records)
        log_metrics(self.client, run_id, counts)
        self.client.set_terminated(run_id, status=status)

    def fail_parent(self, run_id: str, *, error: str) -> None:
        """End a parent run that could not start its sweep (its description stays the study's)."""
        self._set_tags(run_id, {TAG_ERROR: _tail(error)})
        self.client.set_terminated(run_id, status="FAILED")

    def kill_stale_children(
        self, parent_id: str, experiment_id: str, *, proven_dead: Callable[[str | None], bool] = lambda tag: True
    ) -> tuple[int, list[Run]]:
        """Children left RUNNING by a driver that died: mark them KILLED (they will be rerun). A child whose
        driver (tag ``ablations.driver``) ``proven_dead`` cannot prove gone is left as it is: it is returned."""
        stale = self.client.search_runs(
            [experiment_id],
            filter_string=f"tags.`{MLFLOW_PARENT}` = '{parent_id}' and attributes.status = 'RUNNING'",
            max_results=10000,
        )
        spared = [r for r in stale if not proven_dead(r.data.tags.get(TAG_DRIVER))]
        left = {r.info.run_id for r in spared}
        for r in stale:
            if r.info.run_id not in left:
                self.client.set_tag(r.info.run_id, TAG_ERROR, "left RUNNING by a driver that stopped; rerun")
                self.client.set_terminated(r.info.run_id, status="KILLED")
        return len(stale) - len(spared), spared

    # ------------------------------------------------------------------ trials

    def experiments(self) -> list[Experiment]:
        """Every active experiment of the server (page by page: a shared server may have thousands)."""
        found: list[Experiment] = []
        token = None
        while True:
            page = self.client.search_experiments(view_type=ViewType.ACTIVE_ONLY, page_token=token)
            found += page
            token = page.token
            if not token:
                return found

    def experiment_ids(self) -> list[str]:
        return [e.experiment_id for e in self.experiments()]

    def finished_runs(self, key: str, *, experiment_ids: list[str], limit: int = 10) -> list[Run]:
        """The newest ``limit`` FINISHED runs with trial key ``key`` in those experiments, newest first
        (which of them may be reused is ``ablations.reuse``'s to say)."""
        return list(self.client.search_runs(
            experiment_ids,
            filter_string=f"tags.`{TAG_KEY}` = '{_q(key)}' and attributes.status = 'FINISHED'",
            order_by=["attributes.start_time DESC"],
            max_results=limit,
        ))  # fmt: skip

    def create_trial_run(
        self,
        *,
        experiment_id: str,
        parent_id: str,
        record: TrialRecord,
        params: Mapping[str, Any] | None,
        tags: Mapping[str, str],
        upstream: Mapping[str, str],
        upstream_runs: Mapping[str, str],
    ) -> str:
        all_tags = {
            MLFLOW_PARENT: parent_id,
            TAG_ROLE: "trial",
            TAG_STAGE: record.stage,
            TAG_KEY: record.key,
            TAG_LABELS: json.dumps(dict(record.labels)),
            TAG_UPSTREAM: json.dumps(dict(upstream)),
            TAG_UPSTREAM_RUNS: json.dumps(dict(upstream_runs)),
            **tags,
        }
        run = self.client.create_run(experiment_id, tags=all_tags, run_name=record.name)
        if params is not None:  # None: the trial's worker logs them (one request less for the driver)
            log_params(self.client, run.info.run_id, params)
        return run.info.run_id

    def finish_trial(self, run_id: str, *, result: Mapping[str, Any] | None = None) -> None:
        """Log ``result.json`` (unless the worker already did: ``result=None``), then mark FINISHED."""
        if result is not None:
            log_result(self.client, run_id, result)
        self.client.set_terminated(run_id, status="FINISHED")

    def fail_trial(self, run_id: str, *, error: str, status: str = "FAILED") -> Path | None:
        """``error.txt``, the error's last line as a tag, the status. If the server refuses ``error.txt``
        the whole error goes to the run's description and a local file instead; returns that file."""
        first = next((line for line in error.strip().splitlines()[::-1] if line.strip()), "failed")
        tags = {TAG_ERROR: first[:4000]}
        kept = None
        try:
            self.client.log_text(run_id, error, ERROR_ARTIFACT)
        except Exception as e:  # noqa: BLE001 - the trial's error must outlive a broken store
            self._refused(e)
            kept = self._keep_locally(run_id, error)
            tags[TAG_ERROR_FILE] = str(kept)
            tags[MLFLOW_NOTE] = _tail(f"{error}\n\n({ERROR_ARTIFACT} could not be stored: {e}; kept in {kept})")
        self._set_tags(run_id, tags)
        self.client.set_terminated(run_id, status=status)
        return kept

    def _refused(self, error: BaseException) -> None:
        self.upload_error = self.upload_error or str(error)

    def _keep_locally(self, run_id: str, error: str) -> Path:
        where = (self.local_dir or Path(tempfile.gettempdir()) / "ablations-runs") / "errors"
        where.mkdir(parents=True, exist_ok=True)
        path = where / f"{run_id}.txt"
        path.write_text(error)
        return path

    def skip_trial(self, run_id: str, *, because: str) -> None:
        self.client.set_tag(run_id, TAG_SKIPPED, because)
        self.client.set_terminated(run_id, status="KILLED")

    def read_result(self, run_id: str) -> dict[str, Any]:
        with tempfile.TemporaryDirectory(prefix="ablations-result-") as tmp:
            local = self.client.download_artifacts(run_id, RESULT_ARTIFACT, tmp)
            return json.loads(Path(local).read_text())

    # ------------------------------------------------------------------ reading a sweep back

    def read_sweep(self, sweep: str) -> tuple[Run, list[TrialRecord]] | None:
        """The most recently opened parent run of ``sweep`` and its trials (results re-read)."""
        exp_id = self.experiment_id(sweep, create=False)
        if exp_id is None:
            return None
        parents = self.parents(sweep, exp_id)
        if not parents:
            return None
        parent = parents[0]
        listed = self.listed_trials(parent, self.children(parent, exp_id))
        records = []
        for item in listed:
            rec = TrialRecord(key=item["key"], stage=item["stage"], name=item["name"], labels=item["labels"])
            rec.run_id = item.get("run_id")
            if rec.run_id:
                run = self.client.get_run(rec.run_id)
                rec.status = {"FINISHED": FINISHED, "FAILED": FAILED, "RUNNING": RUNNING}.get(run.info.status, SKIPPED)
                rec.episodes = int(run.data.tags.get(TAG_EPISODES, "0"))
                rec.error = run.data.tags.get(TAG_ERROR)
                if rec.status == FINISHED:
                    rec.result = self.read_result(rec.run_id)
            records.append(rec)
        return parent, records

    def children(self, parent: Run, experiment_id: str) -> list[Run]:
        """The child runs of a parent run, oldest first."""
        found = self.client.search_runs(
            [experiment_id], filter_string=f"tags.`{MLFLOW_PARENT}` = '{parent.info.run_id}'", max_results=10000
        )
        return sorted(found, key=lambda r: r.info.start_time or 0)

    def listed_trials(self, parent: Run, children: list[Run]) -> list[dict[str, Any]]:
        """The sweep's trials as listed on its parent (``write_trials``), each with its run: the listed
        one, else the newest child run of its key (a trial that ran after the list was written). A
        parent without a list (a sweep from before lists were written at open) lists its children."""
        newest = {r.data.tags.get(TAG_KEY, ""): r.info.run_id for r in children}  # oldest first: the last wins
        try:
            with tempfile.TemporaryDirectory(prefix="ablations-trials-") as tmp:
                listed = json.loads(Path(self.client.download_artifacts(parent.info.run_id, TRIALS_ARTIFACT, tmp)).read_text())
        except (MlflowException, OSError, ValueError):
            return [
                {"key": r.data.tags.get(TAG_KEY, ""), "stage": r.data.tags.get(TAG_STAGE, ""), "name": r.info.run_name,
                 "labels": json.loads(r.data.tags.get(TAG_LABELS, "{}")), "run_id": r.info.run_id}
                for r in children
            ]  # fmt: skip
        for item in listed:
            item["run_id"] = newest.get(item["key"]) or item.get("run_id")
        return listed

    def _set_tags(self, run_id: str, tags: Mapping[str, str]) -> None:
        self.client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])


def _q(value: str) -> str:
    """Escape a value for an MLflow filter string literal."""
    return value.replace("\\", "\\\\").replace("'", "\\'")

"""MLflow bookkeeping of sweeps: one parent run per sweep, one child run per trial, found by tags.

Everything goes through ``MlflowClient(tracking_uri=...)`` against a tracking server (the embedded one
or a cluster's), never a local store, so that the driver and any number of Ray workers can write at
once. A trial's identity is its content key (tag ``ablations.trial_key``): a FINISHED run with that key
is a result that can be reused, if it passes ``ablations.reuse``'s checks (a platform experiment, the
artifacts verify against the digests logged at finish). The driver owns each run's lifecycle: it creates
the run and sets its terminal status; the worker logs params, metrics, artifacts, ``result.json`` and the
manifest into it (``ablations.context.run_trial``, ``ablations.manifest``).

An artifact the server refuses to store (a read-only or full store: HTTP 500) fails at once with the
server's reason (``ablations.uploads``, which every ``Tracker`` sets up); the driver then keeps a trial's
error in the run's description and a local file, and still ends every run, so no run stays RUNNING
because its store broke. The names here are the ones on runs (tags, artifacts); the trial record the
driver fills in is ``ablations.trialrecord``'s, and a sweep is read back by ``ablations.readback``.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from mlflow import MlflowClient
from mlflow.entities import Experiment, Metric, Param, Run, RunTag, ViewType
from mlflow.exceptions import MlflowException

from ablations.trialrecord import (  # the trial record and its statuses, for the modules that write runs
    FAILED as FAILED,
    FINISHED as FINISHED,
    PENDING as PENDING,
    REUSED as REUSED,
    RUNNING as RUNNING,
    SKIPPED as SKIPPED,
    TrialRecord as TrialRecord,
    status_of as status_of,
)
from ablations.uploads import (  # the upload guard, for the modules that log artifacts through a Tracker
    ArtifactRejected as ArtifactRejected,
    guard_uploads,
    uploaded_digests as uploaded_digests,
)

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


def quiet_mlflow() -> None:
    """Keep MLflow from printing run URLs and download progress bars into the sweep's display."""
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")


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
        return list(
            self.client.search_runs(
                experiment_ids,
                filter_string=f"tags.`{TAG_KEY}` = '{_q(key)}' and attributes.status = 'FINISHED'",
                order_by=["attributes.start_time DESC"],
                max_results=limit,
            )
        )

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

    # ------------------------------------------------------------------ a sweep's runs (ablations.readback reads them)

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
                listed = json.loads(
                    Path(self.client.download_artifacts(parent.info.run_id, TRIALS_ARTIFACT, tmp)).read_text()
                )
        except (MlflowException, OSError, ValueError):
            return [
                {
                    "key": r.data.tags.get(TAG_KEY, ""),
                    "stage": r.data.tags.get(TAG_STAGE, ""),
                    "name": r.info.run_name,
                    "labels": json.loads(r.data.tags.get(TAG_LABELS, "{}")),
                    "run_id": r.info.run_id,
                }
                for r in children
            ]
        for item in listed:
            item["run_id"] = newest.get(item["key"]) or item.get("run_id")
        return listed

    def _set_tags(self, run_id: str, tags: Mapping[str, str]) -> None:
        self.client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])


def _q(value: str) -> str:
    """Escape a value for an MLflow filter string literal."""
    return value.replace("\\", "\\\\").replace("'", "\\'")

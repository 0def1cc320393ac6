"""The one reader of a sweep: its newest parent run and every trial as a ``TrialRecord``, from MLflow.

``ablations runs`` (``ablations.runs_table``), ``ablations report`` (``dashboards.collect``) and scripts
read a sweep through ``read_sweep``. The trials are those the parent run lists (``Tracker.write_trials``),
each with its run: found in one search for the parent's children, reused trials of other sweeps by id,
the results of finished ones fetched in parallel. A record read back carries what its run holds: its
status (``status_of``), error, episodes, params (JSON-decoded), latest metrics, tags, upstream trial
keys and runs, and its params merged along its lineage.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

from mlflow.entities import Run, ViewType

from ablations.track import (
    FINISHED,
    TAG_EPISODES,
    TAG_ERROR,
    TAG_ROLE,
    TAG_SUMMARY,
    TAG_SWEEP,
    TAG_UPSTREAM,
    TAG_UPSTREAM_RUNS,
    Tracker,
    TrialRecord,
    status_of,
)

_READERS = 8


class SweepRead(NamedTuple):
    """A sweep read back: its most recently opened parent run and its trials in plan order."""

    parent: Run
    records: list[TrialRecord]

    @property
    def stages(self) -> list[str]:
        """The stages of its trials, in plan order."""
        return list(dict.fromkeys(r.stage for r in self.records))

    @property
    def summary_stages(self) -> list[str]:
        """The stages the study summarises (tag ``ablations.summary_stages``); every stage if it names none."""
        return json.loads(self.parent.data.tags.get(TAG_SUMMARY, "[]")) or sorted({r.stage for r in self.records})


def _decode(value: str) -> Any:
    try:
        return json.loads(value)
    except (TypeError, ValueError):
        return value


def sweep_names(tracker: Tracker) -> list[str]:
    """Names of every sweep with a parent run on the server, sorted."""
    ids = [e.experiment_id for e in tracker.client.search_experiments(view_type=ViewType.ACTIVE_ONLY)]
    if not ids:
        return []
    runs = tracker.client.search_runs(ids, filter_string=f"tags.`{TAG_ROLE}` = 'sweep'", max_results=5000)
    return sorted({r.data.tags[TAG_SWEEP] for r in runs if TAG_SWEEP in r.data.tags})


def _fill(record: TrialRecord, run: Run) -> None:
    tags = run.data.tags
    record.status = status_of(run.info.status)
    record.error = tags.get(TAG_ERROR)
    record.episodes = int(tags.get(TAG_EPISODES, "0"))
    record.params = {k: _decode(v) for k, v in run.data.params.items()}
    record.metrics = dict(run.data.metrics)
    record.tags = dict(tags)
    record.upstream = json.loads(tags.get(TAG_UPSTREAM, "{}"))
    record.upstream_runs = json.loads(tags.get(TAG_UPSTREAM_RUNS, "{}"))


def _lineage(run_id: str, runs: Mapping[str, Run]) -> dict[str, Any]:
    """A trial's params, then each ancestor's it does not set (breadth first: the nearest wins)."""
    merged: dict[str, Any] = {}
    pending, seen = [run_id], set()
    while pending:
        current = pending.pop(0)
        if current in seen or current not in runs:
            continue
        seen.add(current)
        for k, v in runs[current].data.params.items():
            merged.setdefault(k, _decode(v))
        pending.extend(json.loads(runs[current].data.tags.get(TAG_UPSTREAM_RUNS, "{}")).values())
    return merged


def read_sweep(tracker: Tracker, sweep: str) -> SweepRead | None:
    """``sweep``'s newest parent run and its trials (results of finished ones read); None if it has none."""
    exp_id = tracker.experiment_id(sweep, create=False)
    parents = tracker.parents(sweep, exp_id) if exp_id is not None else []
    if not parents:
        return None
    parent = parents[0]
    children = tracker.children(parent, exp_id or "")
    runs = {r.info.run_id: r for r in children}
    records = [
        TrialRecord(key=i["key"], stage=i["stage"], name=i["name"], labels=i["labels"], run_id=i.get("run_id"))
        for i in tracker.listed_trials(parent, children)
    ]
    with ThreadPoolExecutor(max_workers=_READERS) as pool:
        # Reused trials may live in other sweeps' experiments: fetched by id.
        elsewhere = [r.run_id for r in records if r.run_id and r.run_id not in runs]
        runs.update({run.info.run_id: run for run in pool.map(tracker.client.get_run, elsewhere)})
        for rec in records:  # a trial with no run yet stays pending
            if rec.run_id in runs:
                _fill(rec, runs[rec.run_id])
        done = [rec for rec in records if rec.status == FINISHED]
        for rec, result in zip(done, pool.map(lambda r: tracker.read_result(r.run_id or ""), done)):
            rec.result = result
    for rec in records:
        if rec.run_id:
            rec.lineage_params = _lineage(rec.run_id, runs)
    return SweepRead(parent=parent, records=records)

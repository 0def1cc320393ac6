"""Which finished runs a sweep may reuse: trial runs of this platform's experiments whose artifacts verify.

A trial's key (tag ``ablations.trial_key``) is a hash of what it computes, so anyone can predict it and
plant a FINISHED run with a made-up ``result.json`` under it. A run is reused only if

- it is on this sweep's tracking server (the only one searched) in an experiment a sweep of this
  platform made: tagged ``ablations.experiment`` (set whenever a sweep creates or opens its
  experiment), or, made before that tag, holding a sweep's parent run of the experiment's own name;
- it is a trial run (tag ``ablations.role`` = ``trial``), and
- its artifacts verify (``ablations.manifest.check_run``): the result and every file of its manifest
  present, the result matching the digest logged at finish.

Not only the study's own experiment: studies share trials on purpose (the simulated evaluations reuse
``label_fraction``'s dataset, proxy and teachers), and any study of the project may be the one that
trained a shared trial first. A run that fails a check is not reused (a warning names it and why) and
the next candidate of its key is tried, else the trial is computed again. A run that finished before
manifests were logged (no ``ablations.manifest_sha256``), in a platform experiment, is still reused:
refusing it would retrain every earlier study; the sweep says how many such runs it took.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from mlflow.entities import Experiment, Run

from ablations.manifest import check_run
from ablations.plan import Plan, Trial
from ablations.track import REUSED, TAG_EPISODES, TAG_PLATFORM, TAG_ROLE, Tracker, TrialRecord

LOOKUP_THREADS = 8
CANDIDATES = 10
"""FINISHED runs of one key looked at, newest first: planted runs cannot hide a good older one."""


@dataclass
class ReuseNotes:
    """What the lookup has to tell: the runs it refused (one line each) and the unverified ones it took."""

    refused: list[str] = field(default_factory=list)
    legacy: int = 0
    """Runs reused that finished before manifests were logged (their artifacts were not checked)."""


class PlatformExperiments:
    """Which experiments of the server a sweep of this platform made (looked up once each)."""

    def __init__(self, tracker: Tracker, experiments: Iterable[Experiment]) -> None:
        self._tracker = tracker
        self._experiments = {e.experiment_id: e for e in experiments}
        self._known: dict[str, bool] = {}
        self._lock = threading.Lock()

    def ids(self) -> list[str]:
        return list(self._experiments)

    def _made_here(self, exp: Experiment) -> bool:
        if TAG_PLATFORM in exp.tags:
            return True
        # Made before the tag: a sweep's parent run of the experiment's own name is in it.
        return bool(self._tracker.parents(exp.name, exp.experiment_id))

    def problem(self, run: Run) -> str | None:
        """Why ``run`` is not a trial run of a platform experiment (None: it is)."""
        exp = self._experiments.get(run.info.experiment_id)
        if exp is None:
            return f"its experiment {run.info.experiment_id} is not an active experiment of this server"
        with self._lock:
            known = self._known.get(exp.experiment_id)
        if known is None:
            known = self._made_here(exp)
            with self._lock:
                self._known[exp.experiment_id] = known
        if not known:
            return f"it is in experiment {exp.name!r}, which no sweep of this platform made"
        if run.data.tags.get(TAG_ROLE) != "trial":
            return f"it is not a sweep's trial run (tag {TAG_ROLE} is {run.data.tags.get(TAG_ROLE)!r})"
        return None


def _refusal(trial: Trial, refused: list[tuple[str, str]], taken: str | None) -> list[str]:
    then = f"reusing run {taken} instead" if taken else "it will be computed again"
    return [f"not reusing run {run_id} for {trial.name}: {why}; {then}" for run_id, why in refused]


def reuse_finished(*, plan: Plan, tracker: Tracker, records: dict[str, TrialRecord], forced: set[str]) -> ReuseNotes:
    """Mark every trial that has a reusable FINISHED run as reused, with its verified result.

    A few searches and downloads per trial, several trials at once: a 2 000-trial sweep resumes in
    seconds rather than minutes of one-by-one requests.
    """
    experiments = PlatformExperiments(tracker, tracker.experiments())
    ids = experiments.ids()
    client = tracker.client

    def lookup(trial: Trial) -> tuple[Trial, Run | None, dict | None, bool, list[str]]:
        refused: list[tuple[str, str]] = []
        for run in tracker.finished_runs(trial.key, experiment_ids=ids, limit=CANDIDATES):
            why = experiments.problem(run)
            if why is None:
                checked = check_run(client, run)
                if checked.problem is None:
                    return trial, run, checked.result, checked.legacy, _refusal(trial, refused, run.info.run_id)
                why = checked.problem
            refused.append((run.info.run_id, why))
        return trial, None, None, False, _refusal(trial, refused, None)

    notes = ReuseNotes()
    wanted = [t for t in plan if t.stage not in forced]
    if not ids:  # no active experiment: nothing to search
        return notes
    with ThreadPoolExecutor(max_workers=LOOKUP_THREADS, thread_name_prefix="ablations-reuse") as pool:
        found = list(pool.map(lookup, wanted))
    for trial, run, result, legacy, refused in found:
        notes.refused += refused
        if run is None:
            continue
        rec = records[trial.key]
        rec.status, rec.run_id, rec.result = REUSED, run.info.run_id, result
        rec.episodes = int(run.data.tags.get(TAG_EPISODES, "0"))
        notes.legacy += legacy
    return notes

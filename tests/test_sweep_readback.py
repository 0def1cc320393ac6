"""Reading a sweep back while it runs: the trial list is on the parent run from the moment the sweep
opens, so ``ablations runs`` and ``ablations report`` see the trials it reused from other sweeps as well
as the ones it has started, each with its run (a real MLflow server)."""

from __future__ import annotations

import uuid

from ablations.track import FINISHED, PENDING, REUSED, RUNNING, TrialRecord, Tracker

from dashboards.collect import collect_sweep


def _trial(tracker: Tracker, *, experiment_id: str, parent_id: str, record: TrialRecord) -> str:
    return tracker.create_trial_run(
        experiment_id=experiment_id, parent_id=parent_id, record=record, params={"seed": 0}, tags={},
        upstream={}, upstream_runs={},
    )  # fmt: skip


def test_a_running_sweep_lists_its_reused_and_its_started_trials(mlflow_server: str) -> None:
    tracker = Tracker(mlflow_server)
    name = f"readback-{uuid.uuid4().hex[:8]}"
    # An earlier sweep finished the data trial; this one reuses it.
    earlier_exp = tracker.experiment_id(f"{name}-earlier")
    earlier_parent, _ = tracker.open_parent(experiment_id=earlier_exp, sweep=f"{name}-earlier", spec_hash="e", tags={})
    data = TrialRecord(key="k-data", stage="data", name="data[seed=0]", labels={"seed": 0})
    data_run = _trial(tracker, experiment_id=earlier_exp, parent_id=earlier_parent, record=data)
    tracker.finish_trial(data_run, result={"n_scenes": 7})

    exp = tracker.experiment_id(name)
    parent, _ = tracker.open_parent(experiment_id=exp, sweep=name, spec_hash="s", tags={})
    data.status, data.run_id = REUSED, data_run
    train = [TrialRecord(key=f"k-train-{i}", stage="train", name=f"train[lr={i},seed=0]", labels={"lr": i, "seed": 0})
             for i in (1, 2)]  # fmt: skip
    tracker.write_trials(parent, [data, *train])  # as run_sweep does when it opens the parent
    # The sweep has started one of its two trials since, and it has not finished.
    started = _trial(tracker, experiment_id=exp, parent_id=parent, record=train[0])

    _, records = tracker.read_sweep(name)
    by_key = {r.key: r for r in records}
    assert list(by_key) == ["k-data", "k-train-1", "k-train-2"]
    assert (by_key["k-data"].run_id, by_key["k-data"].status) == (data_run, FINISHED)
    assert by_key["k-data"].result == {"n_scenes": 7}
    assert (by_key["k-train-1"].run_id, by_key["k-train-1"].status) == (started, RUNNING)
    assert by_key["k-train-2"].run_id is None

    sweep = collect_sweep(tracking_uri=mlflow_server, sweep=name)
    statuses = {t.name: t.status for t in sweep.trials}
    assert statuses == {"data[seed=0]": FINISHED, "train[lr=1,seed=0]": RUNNING, "train[lr=2,seed=0]": PENDING}
    assert sweep.stages == ("data", "train")

    # A retry of the started trial (a newer child of the same key) is the one read back.
    tracker.fail_trial(started, error="worker lost", status="KILLED")
    retry = _trial(tracker, experiment_id=exp, parent_id=parent, record=train[0])
    tracker.finish_trial(retry, result={"loss": 0.5})
    _, records = tracker.read_sweep(name)
    assert {r.key: (r.run_id, r.status) for r in records}["k-train-1"] == (retry, FINISHED)

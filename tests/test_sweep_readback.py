"""Reading a sweep back while it runs: the trial list is on the parent run from the moment the sweep
opens, so ``ablations runs`` and ``ablations report`` see the trials it reused from other sweeps as well
as the ones it has started, each with its run (a real MLflow server)."""

from __future__ import annotations

import uuid

from ablations.readback import read_sweep
from ablations.track import FINISHED, PENDING, REUSED, RUNNING, Tracker, TrialRecord

from dashboards.collect import collect_sweep


def _trial(
    tracker: Tracker, *, experiment_id: str, parent_id: str, record: TrialRecord, params: dict | None = None
) -> str:
    return tracker.create_trial_run(
        experiment_id=experiment_id,
        parent_id=parent_id,
        record=record,
        params=params or {"seed": 0},
        tags={},
        upstream={},
        upstream_runs={},
    )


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
    train = [
        TrialRecord(key=f"k-train-{i}", stage="train", name=f"train[lr={i},seed=0]", labels={"lr": i, "seed": 0})
        for i in (1, 2)
    ]
    tracker.write_trials(parent, [data, *train])  # as run_sweep does when it opens the parent
    # The sweep has started one of its two trials since, and it has not finished.
    started = _trial(tracker, experiment_id=exp, parent_id=parent, record=train[0])

    _, records = read_sweep(tracker, name)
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
    _, records = read_sweep(tracker, name)
    assert {r.key: (r.run_id, r.status) for r in records}["k-train-1"] == (retry, FINISHED)


def test_the_report_takes_roles_from_results_and_logged_models_not_metric_names(mlflow_server: str) -> None:
    from ablations.registry import TAG_MODEL
    from ablations.track import log_metrics

    tracker = Tracker(mlflow_server)
    name = f"roles-{uuid.uuid4().hex[:8]}"
    exp = tracker.experiment_id(name)
    parent, _ = tracker.open_parent(experiment_id=exp, sweep=name, spec_hash="s", tags={})
    records = [
        TrialRecord(key=f"k-{s}", stage=s, name=f"{s}[seed=0]", labels={"seed": 0})
        for s in ("judge", "net", "misc", "sets")
    ]
    tracker.write_trials(parent, records)
    # "sets" has the parameter that runs from before steps declared roles were told apart by
    params = {"sets": {"seed": 0, "angles_sampled": 64}}
    runs = {
        r.stage: _trial(tracker, experiment_id=exp, parent_id=parent, record=r, params=params.get(r.stage))
        for r in records
    }
    # a metric that reads as a grasp network's: what the run declares wins
    log_metrics(tracker.client, runs["judge"], {"proxy_success_rate": 0.5, "a_ci_low": 0.3})
    tracker.finish_trial(runs["judge"], result={"role": "evaluation", "score": 1.0})
    # no role in the result: the model it logged is named by its role
    model = tracker.client.create_logged_model(exp, name="proxy", source_run_id=runs["net"])
    tracker.client.set_tag(runs["net"], TAG_MODEL, f"models:/{model.model_id}")
    tracker.finish_trial(runs["net"], result={"score": 2.0})
    tracker.finish_trial(runs["misc"], result={"score": 3.0})
    # a role the report does not show apart is "other", not a guess from the parameters
    tracker.finish_trial(runs["sets"], result={"role": "label_sets", "n_labels": 9})

    sweep = collect_sweep(tracking_uri=mlflow_server, sweep=name)
    assert sweep.roles == {"judge": "evaluation", "net": "proxy", "misc": "other", "sets": "other"}
    by_stage = {t.stage: t for t in sweep.trials}
    assert by_stage["judge"].metrics["a_ci_low"] == 0.3 and by_stage["net"].params == {"seed": 0}
    assert by_stage["net"].tags[TAG_MODEL] == f"models:/{model.model_id}"

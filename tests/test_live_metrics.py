"""Live metrics (issue 17): a running trial's metrics, loss points and progress are readable through the
tracking server's REST API before it finishes, and the sweep's display shows its count and an ETA.

A real sweep on the session's Ray and MLflow server; the toy step (``tests.toy_steps:live``) logs, then
parks on a file the test writes only once it has read what the step logged.
"""

from __future__ import annotations

import io
import json
import re
import threading
import time
import urllib.parse
import urllib.request
import uuid
from pathlib import Path
from typing import Any

import pytest
from ablations.progress import SweepProgress
from ablations.runlog import RunLog
from ablations.spec import load_study
from ablations.sweep import run_sweep
from ablations.track import TrialRecord
from ablations.trialprogress import PROGRESS_TAG, TrialProgress, format_duration, running_progress
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException
from rich.console import Console

from tests.toy_steps import wait_for

pytestmark = pytest.mark.usefixtures("ray_session", "mlflow_server")

LIVE = """\
name: {name}
stages:
  work:
    step: tests.toy_steps:live
    params: {{signal_dir: "{sig}", salt: {salt}}}
"""


def rest(uri: str, endpoint: str, **query: Any) -> dict[str, Any]:
    """GET an MLflow REST endpoint of the test's server (what the UI and any client read)."""
    url = f"{uri}/api/2.0/mlflow/{endpoint}?{urllib.parse.urlencode(query)}"
    with urllib.request.urlopen(url, timeout=30) as response:
        return json.loads(response.read())


def _plain(text: str) -> str:
    """The terminal's text without its colour and cursor codes."""
    return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)


def until(check: Any, *, timeout_s: float = 60.0, what: Any) -> Any:
    """Poll ``check()`` until it returns something truthy (the flush and poll intervals are seconds)."""
    deadline = time.monotonic() + timeout_s
    while not (found := check()):
        assert time.monotonic() < deadline, f"never saw {what() if callable(what) else what}"
        time.sleep(0.2)
    return found


def test_a_running_trials_metrics_and_progress_are_readable_before_it_finishes(
    tmp_path: Path, mlflow_server: str
) -> None:
    salt = uuid.uuid4().hex[:8]
    sig = tmp_path / "signals"
    sig.mkdir()
    study_file = tmp_path / "live.yaml"
    study_file.write_text(LIVE.format(name=f"toy-live-{salt}", sig=sig, salt=salt))
    screen = io.StringIO()
    # A terminal console: the live display redraws while the trial runs, as a user sees it.
    console = Console(file=screen, force_terminal=True, width=200)
    outcome: list[Any] = []
    sweep = threading.Thread(
        target=lambda: outcome.append(
            run_sweep(load_study(study_file), tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=console)
        )
    )
    sweep.start()
    try:
        wait_for(sig / "logged", timeout_s=180)
        client = MlflowClient(mlflow_server)
        experiment_id = client.get_experiment_by_name(f"toy-live-{salt}").experiment_id
        trial = client.search_runs([experiment_id], filter_string="tags.`ablations.role` = 'trial'")[0]
        run_id, parent = trial.info.run_id, trial.data.tags["mlflow.parentRunId"]
        # The immediate metric is on the server as soon as the step logged it, the run still RUNNING.
        run = rest(mlflow_server, "runs/get", run_id=run_id)["run"]
        assert run["info"]["status"] == "RUNNING"
        metrics = {m["key"]: m for m in run["data"]["metrics"]}
        assert metrics["val_score"]["value"] == 0.5 and int(metrics["val_score"]["step"]) == 2

        def step_losses() -> list[tuple[int, float]]:
            got = rest(mlflow_server, "metrics/get-history", run_id=run_id, metric_key="step_loss")
            return [(int(m["step"]), m["value"]) for m in got.get("metrics", [])]

        # The queued loss points and the progress follow within the flush interval, each point at its step.
        history = until(lambda: len(step_losses()) == 30 and step_losses(), what="the 30 queued step_loss points")
        assert sorted(history) == [(s, pytest.approx(1.0 / s)) for s in range(1, 31)]

        def progress_tag() -> str | None:
            tags = rest(mlflow_server, "runs/get", run_id=run_id)["run"]["data"]["tags"]
            return next((t["value"] for t in tags if t["key"] == PROGRESS_TAG), None)

        progress = TrialProgress.from_tag(until(progress_tag, what="the progress tag"))
        assert progress is not None and (progress.unit, progress.done, progress.total) == ("epoch", 3, 8)
        # What the driver reads: every running trial of the sweep in one search.
        assert running_progress(client, experiment_id=experiment_id, parent_id=parent) == {run_id: progress}
        # ... and shows beside the running trial: its count and an ETA.
        until(
            lambda: re.search(r"▶ work\S*  epoch 3/8 · ETA \d+s", _plain(screen.getvalue())),
            what=lambda: f"the running trial's epoch and ETA in the display: {_plain(screen.getvalue())[-600:]!r}",
        )
        assert client.get_run(run_id).info.status == "RUNNING"
    finally:
        (sig / "go").write_text("")
        sweep.join(timeout=120)
    assert outcome and outcome[0].exit_code == 0
    # Sent once each: the final flush does not repeat what the background sends already sent.
    assert len(client.get_metric_history(run_id, "step_loss")) == 30
    assert [m.step for m in client.get_metric_history(run_id, "val_score")] == [2]


def test_progress_formatting_and_eta() -> None:
    first = TrialProgress.report(None, done=1, total=8, unit="epoch", now_ms=10_000)
    assert first.describe(10_000) == "epoch 1/8"  # no ETA before the count moves
    later = TrialProgress.report(first, done=3, total=8, unit="epoch", now_ms=70_000)
    # 2 epochs in 60 s: 5 left take 150 s, 10 s of them already gone since the report.
    assert later.eta_s(80_000) == pytest.approx(140.0)
    assert later.describe(80_000) == "epoch 3/8 · ETA 2m20s"
    # A resumed training counts its rate from where it resumed; a new phase (unit or total) restarts it.
    resumed = TrialProgress.report(None, done=5, total=8, unit="epoch", now_ms=0)
    assert TrialProgress.report(resumed, done=6, total=8, unit="epoch", now_ms=30_000).eta_s(30_000) == 60.0
    picks = TrialProgress.report(later, done=0, total=25000, unit="picks", now_ms=90_000)
    picks = TrialProgress.report(picks, done=4200, total=25000, unit="picks", now_ms=132_000)
    assert picks.describe(132_000) == "picks 4200/25000 · ETA 3m28s"
    assert TrialProgress.from_tag(picks.to_tag()) == picks
    assert TrialProgress.from_tag("not json") is None and TrialProgress.from_tag(None) is None
    assert [format_duration(s) for s in (0, 44.2, 130, 3900)] == ["0s", "45s", "2m10s", "1h05m"]


def test_the_display_shows_the_count_beside_a_running_trial() -> None:
    records = [
        TrialRecord(key="k1", stage="teacher", name="teacher[label_fraction=0.1,seed=0]", labels={}),
        TrialRecord(key="k2", stage="teacher", name="teacher[label_fraction=1,seed=0]", labels={}),
    ]
    shown = SweepProgress(records, stages=["teacher"], console=Console(file=io.StringIO(), width=120))
    shown.started("k1")
    shown.started("k2")
    at = TrialProgress.report(None, done=0, total=8, unit="epoch", now_ms=0)
    shown.trial_progress({"k1": TrialProgress.report(at, done=2, total=8, unit="epoch", now_ms=20_000)})
    assert shown.running_line("k1", now_ms=20_000) == "teacher[label_fraction=0.1,seed=0]  epoch 2/8 · ETA 1m00s"
    assert shown.running_line("k2", now_ms=20_000) == "teacher[label_fraction=1,seed=0]"  # nothing reported yet
    shown.records["k1"].status = "finished"
    shown.ended("k1")
    assert shown.running_line("k1") == "teacher[label_fraction=0.1,seed=0]"


def test_a_failed_background_send_is_raised_by_the_next_call(mlflow_server: str) -> None:
    log = RunLog(MlflowClient(mlflow_server), "0" * 32, interval_s=0.1)  # a run that does not exist
    log.log({"loss": 1.0}, step=1, batched=True)
    time.sleep(1.0)
    with pytest.raises(MlflowException):
        log.flush()
    log.flush()  # raised once: the step is told, then goes on
    log.close()

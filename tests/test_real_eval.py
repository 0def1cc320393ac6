"""The real-evaluation study: in process on the pybullet cell, and end to end from booked slots.

In process: sessions cut short by ``keep_going`` resume from the ledger with every pick counted once;
epochs alternate teacher -> student; bad input is refused. End to end: the cell service runs the study
file ``experiments/real_eval.yaml`` in two booked slots against the hardware actor on a real local Ray,
logging to the session's MLflow server; the first slot ends mid-epoch and the second finishes the job.
A job booked by alias judges the runs its aliases named when its first slot started, in every slot: the alias
moves to another version between the two slots, and the second still judges the pinned run (whose files
alone are fetched) and the job's run says what the alias names now; a later booking naming a model the job
did not start with is refused, naming the field and what the job judges (real MLflow model registry).
"""

import subprocess
import sys
import uuid
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from cellbook.cellclient import CellClient
from cellbook.cellconfig import CellServiceConfig
from cellbook.celljob import TAG_JOB, TAG_PINNED, TAG_STATE, job_models
from cellbook.cellservice import CellService
from cellbook.slotbook import BookingRefused
from mlflow import MlflowClient

from grasping.real.drill import FaultDrill
from grasping.real_evaluation import LEDGER, CellStepContext, Ledger, evaluate_on_cell, summarise_ledger
from grasping.stats import wilson_interval
from tests.cell_rigs import JumpClock, log_model_runs, sim_cell, train_tiny_models, wait_until
from tests.inline_ctx import InlineContext

REPO = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).with_name("rerun")


class CellCtx(InlineContext):
    """The inline ctx plus a cell and a slot that ends after ``stop_after`` picks in all."""

    cell = None
    stop_after = None

    def keep_going(self, *, picks_done, epochs_done):
        return self.stop_after is None or picks_done < self.stop_after


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return train_tiny_models(tmp_path_factory.mktemp("models"))


def _paths(models):
    return {name: str(path) for name, path in models.items()}


def test_sessions_resume_from_the_ledger_without_losing_or_repeating_a_pick(models, tmp_path):
    ctx = CellCtx(tmp_path / "ctx")
    assert isinstance(ctx, CellStepContext)
    with sim_cell(n_blocks=8) as cell:
        ctx.cell = cell
        results = []
        for stop_after in (4, 9, None):
            ctx.stop_after = stop_after
            results.append(evaluate_on_cell(ctx, model_paths=_paths(models), picks=16))
    assert [r["status"] for r in results] == ["paused", "paused", "done"]
    assert [r["picks_this_session"] for r in results] == [4, 5, 7]
    ledger = Ledger(ctx.checkpoint_dir / LEDGER)
    assert [p["i"] for p in ledger.picks] == list(range(16))
    assert [p["session"] for p in ledger.picks] == [0] * 4 + [1] * 5 + [2] * 7
    epochs = ledger.of("epoch")
    assert [e["model"] for e in epochs] == [("teacher", "student")[i % 2] for i in range(len(epochs))]
    assert len(epochs) >= 2, "8 blocks cannot last 16 picks: the student must have had an epoch"
    for end in ledger.of("epoch_end"):
        assert end["end"] in ("empty", "failures")
        if end["end"] == "failures":
            tail = [p["success"] for p in ledger.picks if p["epoch"] == end["epoch"]][-5:]
            assert tail == [False] * 5
    final = results[-1]
    for name in ("teacher", "student"):
        made = [p for p in ledger.picks if p["model"] == name]
        wins = sum(p["success"] for p in made)
        assert final["table"][f"{name}_picks"] == len(made)
        assert (final[f"{name}_ci_low"], final[f"{name}_ci_high"]) == pytest.approx(wilson_interval(wins, len(made)))
    assert summarise_ledger(ledger.path)["indices"] == list(range(16))
    # every pick was logged once as a metric, at its own step
    steps = [step for metrics, step in ctx.metrics if "pick_success" in metrics]
    assert steps == list(range(16))
    assert ctx.episodes and all(p.suffix == ".rrd" for p in ctx.episodes)


def test_a_fault_interrupts_keeps_the_picks_and_the_next_session_starts_a_fresh_epoch(models, tmp_path):
    ctx = CellCtx(tmp_path / "ctx")
    with FaultDrill(factory="tests.cell_rigs:sim_cell", kwargs={"n_blocks": 8}, fault_at_picks=[2]) as cell:
        ctx.cell = cell
        first = evaluate_on_cell(ctx, model_paths=_paths(models), picks=5, record=False)
        second = evaluate_on_cell(ctx, model_paths=_paths(models), picks=5, record=False)
    assert first["status"] == "interrupted" and first["fault"]["kind"] == "protective_stop"
    assert first["picks_done"] == 2 and second["status"] == "done" and second["picks_done"] == 5
    ledger = Ledger(ctx.checkpoint_dir / LEDGER)
    assert [p["i"] for p in ledger.picks] == list(range(5))
    faulted = [e for e in ledger.of("epoch_end") if e["end"] == "fault"]
    assert len(faulted) == 1 and faulted[0]["epoch"] == 0 and faulted[0]["picks"] == 2
    assert ledger.picks[2]["epoch"] == 1 and ledger.picks[2]["model"] == "student"


def test_bad_input_is_refused_before_the_cell_moves(models, tmp_path):
    ctx = CellCtx(tmp_path / "ctx")
    with sim_cell() as cell:
        ctx.cell = cell
        with pytest.raises(ValueError, match="picks=0: must be a whole number of at least 1"):
            evaluate_on_cell(ctx, model_paths=_paths(models), picks=0)
        with pytest.raises(ValueError, match="give picks or epochs"):
            evaluate_on_cell(ctx, model_paths=_paths(models))
        with pytest.raises(ValueError, match="give at least one model"):
            evaluate_on_cell(ctx, model_paths={}, picks=3)
        assert cell.picks == 0
        evaluate_on_cell(ctx, model_paths=_paths(models), picks=1, record=False)
        with pytest.raises(ValueError, match=r"started with models \['teacher', 'student'\]"):
            evaluate_on_cell(ctx, model_paths={"student": str(models["student"])}, picks=2)
    with pytest.raises(TypeError, match="needs a ctx with a cell"):
        evaluate_on_cell(InlineContext(tmp_path / "plain"), model_paths=_paths(models), picks=1)


def _job_over_two_slots(
    mlflow_server: str, tmp_path: Path, *, models: list[str], picks: int, first_picks: int, between=None
) -> dict[str, Any]:
    """The cell service runs one job of the study (``models``, ``picks``) in two booked slots of alice's: the
    first ends (its clock jumps to the slot's end) once the job has ``first_picks`` picks, ``between()`` just
    before; then the second finishes it. Returns the (stopped) service, both bookings as they ended and the job."""
    config = CellServiceConfig(
        book=tmp_path / "slots.sqlite",
        cell_factory="tests.cell_rigs:sim_cell",
        cell_kwargs={"n_blocks": 20},
        studies=[REPO / "experiments" / "real_eval.yaml"],
        port=0,
        actor_name=f"robot-cell-{uuid.uuid4().hex[:6]}",
        stop_margin_s=0.0,
        min_slot_s=1,
        poll_s=0.1,
    )
    clock = JumpClock()  # the slot book's clock: the test ends the first slot after a few picks
    with CellService(config, tracking_uri=mlflow_server, runs_root=tmp_path / "runs", clock=clock) as service:
        olga, alice = (CellClient(service.url, user=u) for u in ("olga", "alice"))
        olga.grant_operator("olga")
        now = clock()
        olga.open_window(start=now, end=now + timedelta(hours=1))
        first = alice.book(
            study="real_eval", models=models, start=now + timedelta(seconds=1), length_s=600, picks=picks
        )
        second = alice.book(
            study="real_eval",
            models=models,
            picks=picks,
            length_s=600,
            start=datetime.fromisoformat(first["end"]) + timedelta(seconds=1),
        )
        assert second["job_id"] == first["job_id"]
        wait_until(
            lambda: alice.job(first["job_id"])["progress"].get("picks_done", 0) >= first_picks,
            timeout_s=300,
            what=f"{first_picks} picks",
        )
        if between is not None:
            between()
        clock.jump_to(datetime.fromisoformat(first["end"]))
        wait_until(lambda: alice.bookings(states=["interrupted"]), timeout_s=300, what="the first slot to end")
        job = wait_until(
            lambda: (j := alice.job(first["job_id"]))["finished"] and j,
            timeout_s=300,
            poll_s=0.5,
            what="the job to finish in the second slot",
        )
        wait_until(lambda: len(service.runner.outcomes) == 2, timeout_s=60, what="the second slot's outcome")
        slots = {b["id"]: b for b in alice.bookings(owner="alice")}
    return {"service": service, "first": slots[first["id"]], "second": slots[second["id"]], "job": job}


def test_the_study_runs_end_to_end_from_booked_slots(models, mlflow_server, ray_session, tmp_path):
    runs = log_model_runs(mlflow_server, models)
    picks = 28
    # 3 picks into the first epoch (20 blocks; five failures in a row cannot have happened yet), end the slot
    ran = _job_over_two_slots(
        mlflow_server,
        tmp_path,
        models=[f"teacher={runs['teacher']}", f"student={runs['student']}"],
        picks=picks,
        first_picks=3,
    )
    b1, b2, job = ran["first"], ran["second"], ran["job"]
    assert b1["state"] == "interrupted" and 3 <= b1["progress"]["picks_done"] < picks
    assert (
        b2["state"] == "done"
        and b1["progress"]["picks_done"] + b2["progress"]["picks_done"] == picks == job["progress"]["picks_done"]
    )

    ledger = Ledger(tmp_path / "runs" / "checkpoints" / b1["job_id"] / LEDGER)
    assert [p["i"] for p in ledger.picks] == list(range(picks))
    last_of_first = [p for p in ledger.picks if p["session"] == 0][-1]
    first_of_second = [p for p in ledger.picks if p["session"] == 1][0]
    assert first_of_second["epoch"] == last_of_first["epoch"], "the first slot should have ended mid-epoch"
    assert [e["model"] for e in ledger.of("epoch")][:2] == ["teacher", "student"]

    client = MlflowClient(tracking_uri=mlflow_server)
    exp = client.get_experiment_by_name("real_eval")
    (run,) = client.search_runs([exp.experiment_id], filter_string=f"tags.`{TAG_JOB}` = '{b1['job_id']}'")
    assert run.info.status == "FINISHED" and run.data.tags[TAG_STATE] == "done"
    history = client.get_metric_history(run.info.run_id, "pick_success")
    assert sorted(m.step for m in history) == list(range(picks))
    assert {"teacher_success_rate", "student_success_rate", "teacher_ci_low"} <= set(run.data.metrics)
    episodes = [f.path for f in client.list_artifacts(run.info.run_id, "episodes")]
    assert any("-s000" in p for p in episodes) and any("-s001" in p for p in episodes)
    assert run.data.tags["ablations.episodes"] == str(len(episodes))  # counted over both slots
    local = client.download_artifacts(run.info.run_id, episodes[0], str(tmp_path / "dl"))
    subprocess.run([str(RERUN), "rrd", "verify", local], check=True, capture_output=True)


@pytest.fixture
def registered(models, mlflow_server) -> dict[str, Any]:
    """A registered student with two versions, as a sweep and its ``--force`` rerun register them: 1 the
    student's run, 2 a rerun of its trial (another network, the same stage); no alias yet."""
    runs = log_model_runs(mlflow_server, models)
    (rerun,) = log_model_runs(mlflow_server, {"student": models["teacher"]}).values()
    client = MlflowClient(tracking_uri=mlflow_server)
    name = f"pin-{uuid.uuid4().hex[:6]}-student"
    client.create_registered_model(name)
    for run_id in (runs["student"], rerun):
        client.create_model_version(name, source=f"runs:/{run_id}/model", run_id=run_id, await_creation_for=0)
    return {"client": client, "name": name, "runs": runs, "rerun": rerun}


def test_a_moved_alias_does_not_change_the_model_a_running_job_judges(registered, mlflow_server, ray_session, tmp_path):
    client, runs, rerun = registered["client"], registered["runs"], registered["rerun"]
    client.set_registered_model_alias(registered["name"], "f0_5", "1")
    picks = 6
    ran = _job_over_two_slots(
        mlflow_server,
        tmp_path,
        # the student bare, named by its run's stage tag, as the second slot must find it again
        models=[f"teacher={runs['teacher']}", f"models:/{registered['name']}@f0.5"],
        picks=picks,
        first_picks=2,
        # a --force rerun moves the alias mid-job
        between=lambda: client.set_registered_model_alias(registered["name"], "f0_5", "2"),
    )
    pinned = {"teacher": runs["teacher"], "student": runs["student"]}
    early, late = ran["service"].runner.outcomes
    assert (early.state, late.state) == ("interrupted", "done") and late.error is None, late
    assert early.run_id == late.run_id
    assert not (tmp_path / "runs" / "cache" / rerun).exists(), "the second slot fetched the model the alias moved to"
    assert early.models == late.models == pinned
    run = client.get_run(late.run_id)
    assert run.data.tags[TAG_JOB] == ran["job"]["job_id"]
    logged = {k: v for k, v in run.data.params.items() if k.startswith("model_runs.")}
    assert logged == {f"model_runs.{n}": r for n, r in pinned.items()}
    note = run.data.tags[f"{TAG_PINNED}.student"]
    assert f"booking {ran['second']['id']}" in note and rerun in note and "version 2" in note
    assert runs["student"] in note and f"{TAG_PINNED}.teacher" not in run.data.tags  # a run id cannot move
    ledger = Ledger(tmp_path / "runs" / "checkpoints" / ran["job"]["job_id"] / LEDGER)
    assert [p["i"] for p in ledger.picks] == list(range(picks))
    assert [s["n"] for s in ledger.of("session")] == [0, 1]


def test_a_later_slot_that_names_another_model_than_its_job_started_with_is_refused(registered):
    client, runs, other = registered["client"], registered["runs"], registered["rerun"]
    client.set_registered_model_alias(registered["name"], "f0_5", "2")
    alias = f"models:/{registered['name']}@f0_5"
    params = {
        "model_runs.teacher": runs["teacher"],
        "model_runs.student": runs["student"],
        "model_refs.teacher": runs["teacher"],
        "model_refs.student": alias,
    }
    artifact = "model/model.pt"
    # the job's own references (the alias as written in a booking, too) judge its pinned runs
    got, moved = job_models(client, params, [runs["teacher"], f"models:/{registered['name']}@f0.5"], artifact=artifact)
    assert got == {"teacher": runs["teacher"], "student": runs["student"]}
    assert list(moved) == ["student"] and other in moved["student"]
    with pytest.raises(BookingRefused, match=r"models\[1\]='student=.*this job judges teacher=.*student=models:/") as e:
        job_models(client, params, [runs["teacher"], f"student={other}"], artifact=artifact)
    assert e.value.reason == "bad_request"
    # a job pinned before its references were recorded: a bare alias finds its name through its run
    old = {k: v for k, v in params.items() if k.startswith("model_runs.")}
    got, moved = job_models(client, old, [f"teacher={runs['teacher']}", alias], artifact=artifact)
    assert got == {"teacher": runs["teacher"], "student": runs["student"]} and list(moved) == ["student"]
    with pytest.raises(BookingRefused, match=r"models\[0\]"):
        job_models(client, old, [f"teacher={other}", alias], artifact=artifact)

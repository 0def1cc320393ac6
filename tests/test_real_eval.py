"""The real-evaluation study: in process on the pybullet cell, and end to end from booked slots.

In process: sessions cut short by ``keep_going`` resume from the ledger with every pick counted once;
epochs alternate teacher -> student; bad input is refused. End to end: the cell service runs the study
file ``experiments/real_eval.yaml`` in two booked slots against the hardware actor on a real local Ray,
logging to the session's MLflow server; the first slot ends mid-epoch and the second finishes the job.
"""

import subprocess
import sys
from datetime import datetime, timedelta
from pathlib import Path

import pytest
from cellbook.cellclient import CellClient
from cellbook.cellconfig import CellServiceConfig
from cellbook.celljob import TAG_JOB, TAG_STATE
from cellbook.cellservice import CellService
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


def test_the_study_runs_end_to_end_from_booked_slots(models, mlflow_server, ray_session, tmp_path):
    runs = log_model_runs(mlflow_server, models)
    config = CellServiceConfig(
        book=tmp_path / "slots.sqlite",
        cell_factory="tests.cell_rigs:sim_cell",
        cell_kwargs={"n_blocks": 20},
        studies=[REPO / "experiments" / "real_eval.yaml"],
        port=0,
        actor_name="robot-cell-e2e",
        stop_margin_s=0.0,
        min_slot_s=1,
        poll_s=0.1,
    )
    picks = 28
    clock = JumpClock()  # the slot book's clock: the test ends the first slot after a few picks
    with CellService(config, tracking_uri=mlflow_server, runs_root=tmp_path / "runs", clock=clock) as service:
        olga, alice = (CellClient(service.url, user=u) for u in ("olga", "alice"))
        olga.grant_operator("olga")
        now = clock()
        olga.open_window(start=now, end=now + timedelta(hours=1))
        models_arg = [f"teacher={runs['teacher']}", f"student={runs['student']}"]
        first = alice.book(
            study="real_eval", models=models_arg, start=now + timedelta(seconds=1), length_s=600, picks=picks
        )
        second = alice.book(
            study="real_eval",
            models=models_arg,
            picks=picks,
            length_s=600,
            start=datetime.fromisoformat(first["end"]) + timedelta(seconds=1),
        )
        assert second["job_id"] == first["job_id"]
        # 3 picks into the first epoch (20 blocks; five failures in a row cannot have happened yet), end the slot
        wait_until(
            lambda: alice.job(first["job_id"])["progress"].get("picks_done", 0) >= 3, timeout_s=300, what="three picks"
        )
        clock.jump_to(datetime.fromisoformat(first["end"]))
        wait_until(lambda: alice.bookings(states=["interrupted"]), timeout_s=300, what="the first slot to end")
        job = wait_until(
            lambda: (j := alice.job(first["job_id"]))["finished"] and j,
            timeout_s=300,
            poll_s=0.5,
            what="the job to finish in the second slot",
        )
        slots = {b["id"]: b for b in alice.bookings(owner="alice")}
    b1, b2 = slots[first["id"]], slots[second["id"]]
    assert b1["state"] == "interrupted" and 3 <= b1["progress"]["picks_done"] < picks
    assert (
        b2["state"] == "done"
        and b1["progress"]["picks_done"] + b2["progress"]["picks_done"] == picks == job["progress"]["picks_done"]
    )

    ledger = Ledger(tmp_path / "runs" / "checkpoints" / first["job_id"] / LEDGER)
    assert [p["i"] for p in ledger.picks] == list(range(picks))
    last_of_first = [p for p in ledger.picks if p["session"] == 0][-1]
    first_of_second = [p for p in ledger.picks if p["session"] == 1][0]
    assert first_of_second["epoch"] == last_of_first["epoch"], "the first slot should have ended mid-epoch"
    assert [e["model"] for e in ledger.of("epoch")][:2] == ["teacher", "student"]

    client = MlflowClient(tracking_uri=mlflow_server)
    exp = client.get_experiment_by_name("real_eval")
    (run,) = client.search_runs([exp.experiment_id], filter_string=f"tags.`{TAG_JOB}` = '{first['job_id']}'")
    assert run.info.status == "FINISHED" and run.data.tags[TAG_STATE] == "done"
    history = client.get_metric_history(run.info.run_id, "pick_success")
    assert sorted(m.step for m in history) == list(range(picks))
    assert {"teacher_success_rate", "student_success_rate", "teacher_ci_low"} <= set(run.data.metrics)
    episodes = [f.path for f in client.list_artifacts(run.info.run_id, "episodes")]
    assert any("-s000" in p for p in episodes) and any("-s001" in p for p in episodes)
    assert run.data.tags["ablations.episodes"] == str(len(episodes))  # counted over both slots
    local = client.download_artifacts(run.info.run_id, episodes[0], str(tmp_path / "dl"))
    subprocess.run([str(RERUN), "rrd", "verify", local], check=True, capture_output=True)

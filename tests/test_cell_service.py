"""The cell service over HTTP on loopback: concurrent bookings, refusals with reasons, tokens, and a
protective stop that interrupts a job which a later slot resumes. Real SQLite slot book, real local Ray
hosting the pybullet cell in the hardware actor, real MLflow server (the session fixture)."""

import contextlib
import json
import os
import threading
import uuid
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from cellbook.cellclient import CellClient, CellServiceError
from cellbook.cellconfig import CellServiceConfig
from cellbook.celljob import TAG_JOB
from cellbook.cellservice import CellService
from cellbook.slotbook import SlotBook
from mlflow import MlflowClient
from pydantic import ValidationError

from grasping.real_evaluation import LEDGER, Ledger
from tests.cell_rigs import JumpClock, log_model_runs, train_tiny_models, wait_until

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "experiments" / "real_eval.yaml"
TOKENS = {"olga": "olga-token-0123456789", "alice": "alice-token-0123456789", "bob": "bob-token-0123456789"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory, mlflow_server):
    return log_model_runs(mlflow_server, train_tiny_models(tmp_path_factory.mktemp("models")))


@contextlib.contextmanager
def serve(tmp_path, mlflow_server, *, clock=None, tokens=False, **overrides):
    kw = {
        "book": tmp_path / "slots.sqlite",
        "cell_factory": "tests.cell_rigs:sim_cell",
        "studies": [STUDY],
        "port": 0,
        "actor_name": f"cell-{uuid.uuid4().hex[:6]}",
        "stop_margin_s": 0.0,
        "min_slot_s": 1,
        "poll_s": 0.1,
    }
    if tokens:
        path = tmp_path / "tokens.json"
        path.write_text(json.dumps(TOKENS))
        os.chmod(path, 0o600)
        kw["tokens_file"] = path
    service = CellService(
        CellServiceConfig(**{**kw, **overrides}), tracking_uri=mlflow_server, runs_root=tmp_path / "runs", clock=clock
    )
    service.start()
    try:
        clients = {u: CellClient(service.url, user=u, token=TOKENS[u] if tokens else None) for u in TOKENS}
        clients["olga"].grant_operator("olga")
        yield service, clients
    finally:
        service.stop()


def _models(runs):
    return [f"teacher={runs['teacher']}", f"student={runs['student']}"]


def _refused(call, status, reason):
    with pytest.raises(CellServiceError) as info:
        call()
    assert (info.value.status, info.value.reason) == (status, reason), info.value
    return info.value.message


def test_users_booking_at_once_get_slots_that_never_overlap(runs, mlflow_server, ray_session, tmp_path):
    now = datetime.now(UTC)
    # a slot left running by a service that died is interrupted (resumable) when the next one starts
    dead = SlotBook(tmp_path / "slots.sqlite", min_length=timedelta(seconds=1))
    dead.grant_operator("olga", by="olga")
    dead.open_window(by="olga", start=now, end=now + timedelta(minutes=5))
    stale = dead.book(
        who="carl", study="real_eval", models=["m"], start=now, length=timedelta(minutes=5), budget={"picks": 3}
    )
    dead.start_run(stale.id, by="carl")
    with serve(tmp_path, mlflow_server) as (service, c):
        assert service.url.startswith("http://127.0.0.1:")  # loopback unless configured otherwise
        assert dead.get(stale.id).state == "interrupted"
        c["olga"].open_window(start=now, end=now + timedelta(hours=2))
        base = now + timedelta(minutes=30)
        barrier = threading.Barrier(8)

        def attempt(i):
            client = c["alice"] if i % 2 else c["bob"]
            barrier.wait()
            try:  # slot i overlaps slots i-2..i+2: at most every third can be granted
                return client.book(
                    study="real_eval",
                    models=_models(runs),
                    start=base + timedelta(seconds=20 * i),
                    length_s=50,
                    picks=10,
                    new_job=True,
                )
            except CellServiceError as e:
                return e

        with ThreadPoolExecutor(8) as pool:
            results = list(pool.map(attempt, range(8)))
        granted = [r for r in results if isinstance(r, dict)]
        refused = [r for r in results if isinstance(r, CellServiceError)]
        assert granted and refused and len(granted) + len(refused) == 8
        assert {(e.status, e.reason) for e in refused} == {(409, "overlap")}
        listed = sorted(c["bob"].bookings(states=["booked"]), key=lambda b: b["start"])
        assert {b["id"] for b in listed} == {b["id"] for b in granted}
        for a, b in zip(listed, listed[1:]):
            assert a["end"] <= b["start"], f"bookings {a['id']} and {b['id']} overlap"
        assert {b["owner"] for b in listed} <= {"alice", "bob"}


def test_bad_bookings_and_requests_are_refused_with_the_reason(runs, mlflow_server, ray_session, tmp_path):
    with serve(tmp_path, mlflow_server, tokens=True) as (service, c):
        now = datetime.now(UTC)
        c["olga"].open_window(start=now, end=now + timedelta(hours=2))
        alice, bob = c["alice"], c["bob"]
        start = now + timedelta(minutes=10)
        a = alice.book(study="real_eval", models=_models(runs), start=start, length_s=600, picks=20)
        msg = _refused(
            lambda: bob.book(
                study="real_eval", models=_models(runs), start=start + timedelta(minutes=5), length_s=600, picks=5
            ),
            409,
            "overlap",
        )
        assert f"overlaps booking {a['id']} of 'alice'" in msg
        msg = _refused(
            lambda: bob.book(
                study="real_eval", models=_models(runs), start=now + timedelta(hours=3), length_s=60, picks=5
            ),
            409,
            "outside_window",
        )
        assert "not inside an availability window" in msg
        ghost = uuid.uuid4().hex
        msg = _refused(
            lambda: bob.book(
                study="real_eval", models=[f"teacher={ghost}"], start=now + timedelta(hours=1), length_s=60, picks=5
            ),
            409,
            "unknown_model",
        )
        assert f"no MLflow run {ghost!r}" in msg
        bare = (
            MlflowClient(tracking_uri=mlflow_server)
            .create_run(MlflowClient(tracking_uri=mlflow_server).get_run(runs["teacher"]).info.experiment_id)
            .info.run_id
        )
        msg = _refused(
            lambda: bob.book(study="real_eval", models=[bare], start=now + timedelta(hours=1), length_s=60, picks=5),
            409,
            "unknown_model",
        )
        assert "has no model file 'model/model.pt'" in msg
        msg = _refused(
            lambda: bob.book(
                study="real_eval", models=_models(runs), start=now + timedelta(hours=1), length_s=60, picks=0
            ),
            400,
            "bad_quantity",
        )
        assert "picks=0" in msg and "at least 1" in msg
        _refused(
            lambda: bob.book(
                study="sim_eval", models=_models(runs), start=now + timedelta(hours=1), length_s=60, picks=5
            ),
            409,
            "unknown_study",
        )
        _refused(
            lambda: bob.request(
                "POST",
                "/bookings",
                {"study": "real_eval", "models": _models(runs), "start": "tomorrow", "length_s": 60, "picks": 5},
            ),
            400,
            "bad_time",
        )
        # only the owner or an operator may cancel; only an operator opens windows
        assert "belongs to 'alice'" in _refused(lambda: bob.cancel(a["id"]), 403, "forbidden")
        _refused(lambda: bob.open_window(start=now, end=now + timedelta(hours=1)), 403, "forbidden")
        assert c["olga"].cancel(a["id"], reason="maintenance")["state"] == "cancelled"
        # identities are proven by tokens on this service
        _refused(lambda: CellClient(service.url, user="alice").bookings(), 401, "unauthenticated")
        _refused(lambda: CellClient(service.url, user="alice", token=TOKENS["bob"]).bookings(), 401, "unauthenticated")
        assert [b["state"] for b in alice.bookings(owner="alice")] == ["cancelled"]
    with pytest.raises(ValidationError, match="not loopback: give tokens_file"):
        CellServiceConfig(
            book=tmp_path / "b.sqlite", cell_factory="tests.cell_rigs:sim_cell", studies=[STUDY], host="0.0.0.0"
        )


def test_a_protective_stop_interrupts_the_job_keeps_its_picks_and_a_later_slot_resumes_it(
    runs, mlflow_server, ray_session, tmp_path
):
    clock = JumpClock()
    drill = {
        "factory": "tests.cell_rigs:sim_cell",
        "kwargs": {"n_blocks": 12},
        "fault_at_picks": [3],
        "kind": "protective_stop",
    }
    with serve(
        tmp_path, mlflow_server, clock=clock, cell_factory="grasping.real.drill:FaultDrill", cell_kwargs=drill
    ) as (service, c):
        now = clock()
        c["olga"].open_window(start=now, end=now + timedelta(hours=1))
        alice = c["alice"]
        first = alice.book(
            study="real_eval", models=_models(runs), start=now + timedelta(seconds=1), length_s=600, picks=8
        )
        later = alice.book(
            study="real_eval", models=_models(runs), start=datetime.fromisoformat(first["end"]), length_s=600, picks=8
        )
        stopped = wait_until(lambda: alice.bookings(states=["interrupted"]), timeout_s=300, what="the fault")
        assert stopped[0]["id"] == first["id"] and stopped[0]["progress"]["picks_done"] == 3
        status = alice.status()
        assert status["cell"]["fault"]["kind"] == "protective_stop"
        assert {b["id"]: b["state"] for b in alice.bookings()}[later["id"]] == "booked"
        clock.jump_to(datetime.fromisoformat(later["start"]))
        job = wait_until(
            lambda: (j := alice.job(first["job_id"]))["finished"] and j,
            timeout_s=300,
            poll_s=0.5,
            what="the job to finish in the later slot",
        )
        states = {b["id"]: b for b in alice.bookings()}
        cell = alice.status()["cell"]
    assert states[first["id"]]["state"] == "interrupted" and states[first["id"]]["progress"]["picks_done"] == 3
    assert (
        states[later["id"]]["state"] == "done"
        and states[later["id"]]["progress"]["picks_done"] == 5
        and job["progress"]["picks_done"] == 8
    )
    assert cell["fault"] is None and cell["cell"]["drill"]["pick_calls"] == 9  # 8 measured + 1 faulted, no retry
    ledger = Ledger(tmp_path / "runs" / "checkpoints" / first["job_id"] / LEDGER)
    assert [p["i"] for p in ledger.picks] == list(range(8))
    (fault,) = ledger.of("fault")
    assert fault["kind"] == "protective_stop" and fault["session"] == 0
    client = MlflowClient(tracking_uri=mlflow_server)
    exp = client.get_experiment_by_name("real_eval")
    (run,) = client.search_runs([exp.experiment_id], filter_string=f"tags.`{TAG_JOB}` = '{first['job_id']}'")
    assert run.info.status == "FINISHED"
    assert sorted(m.step for m in client.get_metric_history(run.info.run_id, "pick_success")) == list(range(8))


def test_cancelling_a_running_slot_stops_its_job_between_picks_and_keeps_them(
    runs, mlflow_server, ray_session, tmp_path
):
    with serve(tmp_path, mlflow_server, cell_kwargs={"n_blocks": 20}) as (service, c):
        now = datetime.now(UTC)
        c["olga"].open_window(start=now, end=now + timedelta(hours=1))
        b = c["alice"].book(
            study="real_eval", models=_models(runs), start=now + timedelta(seconds=1), length_s=600, picks=500
        )
        wait_until(
            lambda: c["alice"].job(b["job_id"])["progress"].get("picks_done", 0) >= 2, timeout_s=300, what="two picks"
        )
        _refused(lambda: c["bob"].cancel(b["id"]), 403, "forbidden")
        assert c["olga"].cancel(b["id"], reason="gripper pads worn")["state"] == "cancelled"
        wait_until(
            lambda: service.runner.current is None and service.runner.outcomes, timeout_s=300, what="the job to stop"
        )
        job = c["alice"].job(b["job_id"])
        (outcome,) = service.runner.outcomes
        again = c["alice"].book(
            study="real_eval",
            models=_models(runs),
            start=now + timedelta(minutes=20),
            length_s=600,
            picks=500,
            job_id=b["job_id"],
        )
        assert again["job_id"] == b["job_id"]
    assert outcome.state == "cancelled" and outcome.result["status"] == "paused"
    ledger = Ledger(tmp_path / "runs" / "checkpoints" / b["job_id"] / LEDGER)
    assert not job["finished"] and job["progress"]["picks_done"] == len(ledger.picks) >= 2
    assert [p["i"] for p in ledger.picks] == list(range(len(ledger.picks)))

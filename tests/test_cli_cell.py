"""``ablations cell ...`` as users run it: real subprocesses against a real cell service on loopback."""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import uuid
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from ablations.cli import main
from cellbook.cellclient import CellClient
from cellbook.cellconfig import CellServiceConfig
from cellbook.cellservice import CellService
from cellbook.cli_cell import parse_budget_entry, parse_length, parse_time

from tests.cell_rigs import log_model_runs, train_tiny_models

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "experiments" / "real_eval.yaml"
ABLATIONS = Path(sys.executable).with_name("ablations")


# first in the file: it needs the robot_cell resource that the module's service (below) then holds
def test_serve_refuses_a_corrupt_calibration_and_a_bad_config_before_anything_moves(
    tmp_path, mlflow_server, ray_session, capsys
):
    (tmp_path / "calibration.json").write_text('{"format": "grasping-student/camera-calibration", "version": 1,')
    (tmp_path / "real_cell.json").write_text(
        json.dumps({"image_px": 64, "calibration_path": "calibration.json", "robot_host": "192.0.2.1"})
    )
    config = tmp_path / "cell.yaml"
    config.write_text(
        f"book: slots.sqlite\ncell_factory: grasping.real.cell:RealCell.from_file\n"
        f"cell_kwargs: {{path: {tmp_path / 'real_cell.json'}}}\nstudies: [{STUDY}]\nport: 0\n"
    )
    code = main(["cell", "serve", "--config", str(config), "--tracking-uri", mlflow_server, "--once"])
    err = capsys.readouterr().err
    assert code == 2 and "the cell did not start: CalibrationError" in err
    assert "calibration.json: field '<file>': is not valid JSON" in err
    config.write_text(
        f"book: slots.sqlite\ncell_factory: tests.cell_rigs:sim_cell\nstudies: [{STUDY}]\nlisten: 0.0.0.0\n"
    )
    assert main(["cell", "serve", "--config", str(config), "--tracking-uri", mlflow_server]) == 2
    err = capsys.readouterr().err
    assert f"{config}: field 'listen'" in err and "allowed fields" in err


@pytest.fixture(scope="module")
def cell(tmp_path_factory, mlflow_server, ray_session):
    root = tmp_path_factory.mktemp("cli-cell")
    runs = log_model_runs(mlflow_server, train_tiny_models(root / "models"))
    config = CellServiceConfig(
        book=root / "slots.sqlite",
        cell_factory="tests.cell_rigs:sim_cell",
        studies=[STUDY],
        port=0,
        actor_name=f"cell-{uuid.uuid4().hex[:6]}",
        min_slot_s=1,
        operators=["olga"],
    )
    with CellService(config, tracking_uri=mlflow_server, runs_root=root / "runs") as service:
        assert service.book.operators() == ["olga"]
        yield service.url, runs


def cli(url, user, *args, env):
    return subprocess.run(
        [str(ABLATIONS), "cell", *args, "--url", url, "--user", user],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


def test_two_users_booking_the_same_time_from_two_processes_get_one_slot(cell, subprocess_env):
    url, runs = cell
    start = (datetime.now(UTC) + timedelta(hours=1)).isoformat()
    end = (datetime.now(UTC) + timedelta(hours=3)).isoformat()
    opened = subprocess.run(
        [str(ABLATIONS), "cell", "windows", "--open", start, end, "--url", url, "--user", "olga"],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=120,
    )
    assert opened.returncode == 0, opened.stderr
    assert "opened window" in opened.stdout and "availability windows" in opened.stdout
    models = [f"teacher={runs['teacher']}", f"student={runs['student']}"]
    at = (datetime.now(UTC) + timedelta(hours=1, minutes=30)).isoformat()

    def book(user):
        return cli(
            url,
            user,
            "book",
            "real_eval",
            "--models",
            *models,
            "--start",
            at,
            "--length",
            "30m",
            "--picks",
            "100",
            env=subprocess_env,
        )

    with ThreadPoolExecutor(2) as pool:
        results = dict(zip(("ann", "ben"), pool.map(book, ("ann", "ben"))))
    codes = sorted(r.returncode for r in results.values())
    assert codes == [0, 2], {u: (r.returncode, r.stdout, r.stderr) for u, r in results.items()}
    winner = next(u for u, r in results.items() if r.returncode == 0)
    loser = next(u for u, r in results.items() if r.returncode == 2)
    assert "error: overlap: " in results[loser].stderr and f"of {winner!r}" in results[loser].stderr
    assert "booked slot" in results[winner].stdout
    listed = cli(url, winner, "list", "--mine", env=subprocess_env)
    assert listed.returncode == 0 and winner in listed.stdout and "booked" in listed.stdout
    booking_id = CellClient(url, user=winner).bookings(owner=winner)[0]["id"]
    denied = cli(url, loser, "cancel", str(booking_id), env=subprocess_env)
    assert denied.returncode == 2 and "forbidden" in denied.stderr and f"belongs to {winner!r}" in denied.stderr
    done = cli(url, winner, "cancel", str(booking_id), env=subprocess_env)
    assert done.returncode == 0 and "cancelled" in done.stdout
    status = cli(url, winner, "status", env=subprocess_env)
    assert status.returncode == 0 and "tests.cell_rigs:sim_cell" in status.stdout and "idle" in status.stdout


def test_a_second_service_for_the_same_cell_is_refused(cell, tmp_path, mlflow_server, capsys):
    config = tmp_path / "cell.yaml"
    config.write_text(f"book: slots.sqlite\ncell_factory: tests.cell_rigs:sim_cell\nstudies: [{STUDY}]\nport: 0\n")
    assert main(["cell", "serve", "--config", str(config), "--tracking-uri", mlflow_server, "--once"]) == 2
    assert "'robot_cell' resource is held by another actor" in capsys.readouterr().err


def test_usage_errors_exit_2_with_the_reason(cell, subprocess_env, capsys):
    url, runs = cell
    bad = cli(
        url,
        "ann",
        "book",
        "real_eval",
        "--models",
        runs["teacher"],
        "--start",
        "soon",
        "--length",
        "1h",
        "--picks",
        "5",
        env=subprocess_env,
    )
    assert bad.returncode == 2 and "'soon': write an ISO 8601 time" in bad.stderr
    zero = cli(
        url,
        "ann",
        "book",
        "real_eval",
        "--models",
        runs["teacher"],
        "--start",
        "now+2h",
        "--length",
        "1h",
        "--picks",
        "0",
        env=subprocess_env,
    )
    assert zero.returncode == 2 and "bad_quantity" in zero.stderr and "picks=0" in zero.stderr
    spins = cli(
        url,
        "ann",
        "book",
        "real_eval",
        "--models",
        runs["teacher"],
        "--start",
        "now+2h",
        "--length",
        "1h",
        "--budget",
        "spins=3",
        env=subprocess_env,
    )
    assert spins.returncode == 2 and "budget.spins=3" in spins.stderr and "it takes picks, epochs" in spins.stderr
    assert parse_budget_entry(" picks = 400") == ("picks", 400)
    with pytest.raises(argparse.ArgumentTypeError, match="--budget 'picks': write NAME=N"):
        parse_budget_entry("picks")
    assert main(["cell", "list", "--url", "http://127.0.0.1:9", "--user", "ann"]) == 2
    assert "unreachable: no cell service at http://127.0.0.1:9" in capsys.readouterr().err
    now = datetime(2030, 1, 1, tzinfo=UTC)
    assert parse_time("now+90s", now=now) == now + timedelta(seconds=90)
    assert parse_time("2030-01-01T08:00", now=now) == datetime(2030, 1, 1, 8, tzinfo=UTC)
    assert parse_length("4h") == timedelta(hours=4)


def test_only_operators_clear_faults_and_grant_operators(cell, capsys):
    url, _ = cell

    def run(user, *args):
        code = main(["cell", *args, "--url", url, "--user", user])
        out = capsys.readouterr()
        return code, out.out + out.err

    code, text = run("dora", "clear-fault")
    assert code == 2 and "'dora' may not clear a cell fault" in text
    code, text = run("dora", "grant-operator", "dora")
    assert code == 2 and "dora" in text
    assert run("olga", "clear-fault") == (0, "no fault was latched; the cell is ready\n")
    code, text = run("olga", "grant-operator", "dora")
    assert code == 0 and "dora is an operator" in text
    assert run("dora", "clear-fault")[0] == 0


def serve_nothing_started(config, runs):
    """``ablations cell serve`` in a subprocess with its own runs dir and Ray temp dir: (the process, whether
    Ray started, whether the embedded MLflow server started)."""
    from tests.conftest import worker_env

    ray_tmp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    env = {k: v for k, v in worker_env().items() if k != "MLFLOW_TRACKING_URI"}  # the embedded server, in runs
    env["RAY_TMPDIR"] = str(ray_tmp)  # where a local Ray would put its session
    try:
        done = subprocess.run(
            [str(ABLATIONS), "cell", "serve", "--config", str(config), "--runs-dir", str(runs), "--once"],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        return done, bool(list(ray_tmp.iterdir())), runs.exists()
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)


def test_serve_refuses_a_tokens_file_readable_by_others_before_ray_or_mlflow_start(tmp_path):
    tokens = tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"olga": "olga-token-0123456789"}))
    tokens.chmod(0o644)
    config = tmp_path / "cell.yaml"
    config.write_text(
        f"book: slots.sqlite\ncell_factory: tests.cell_rigs:sim_cell\nstudies: [{STUDY}]\n"
        "tokens_file: tokens.json\nport: 0\n"
    )
    done, ray_started, mlflow_started = serve_nothing_started(config, tmp_path / "runs")
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert done.stderr == f"error: {tokens}: tokens_file is readable by others (mode 644); chmod 600 it\n"
    assert not ray_started, "Ray started before the config was checked"
    assert not mlflow_started, "the MLflow server started before the config was checked"
    # the other files the service reads are checked as early: a study file that is not there
    config.write_text("book: slots.sqlite\ncell_factory: tests.cell_rigs:sim_cell\nstudies: [gone.yaml]\nport: 0\n")
    done, ray_started, mlflow_started = serve_nothing_started(config, tmp_path / "runs")
    assert (done.returncode, ray_started, mlflow_started) == (2, False, False), done.stderr
    assert done.stderr.startswith("error: field 'studies': ") and "gone.yaml" in done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr

"""The cluster's tracking store for real: an ``mlflow server`` over a PostgreSQL that this test starts.

PostgreSQL runs from Debian's binaries in a temporary folder, on loopback and a free port, with fsync
off (a throwaway database). It refuses to run as root, so as root it runs as ``nobody`` in a folder
chowned to it. Eight trials held at a barrier then log metrics through the server at once: every value
must arrive, and neither the server's nor PostgreSQL's log may show a lock or deadlock error.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from ablations.server import free_port, start_server, stop_server
from ablations.spec import load_study
from ablations.sweep import run_sweep
from mlflow import MlflowClient
from rich.console import Console

pytestmark = pytest.mark.usefixtures("ray_session")

N_TRIALS, N_STEPS, WIDTH = 8, 20, 10
LOCK_WORDS = ("deadlock", "could not obtain lock", "database is locked", "lock timeout", "OperationalError")


def _pg_bin() -> Path:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found:
        pytest.fail("PostgreSQL is not installed (apt-get install postgresql): this test needs initdb and pg_ctl")
    return Path(found[-1]).parent


def _as_owner(command: list[str]) -> list[str]:
    return ["runuser", "-u", "nobody", "--", *command] if os.getuid() == 0 else command


@pytest.fixture(scope="module")
def postgres() -> Iterator[tuple[str, Path]]:
    """(SQLAlchemy URI of a fresh database, server log) of a PostgreSQL running for this module."""
    bindir = _pg_bin()
    # Short path: the server's unix socket lives here too.
    root = Path(tempfile.mkdtemp(prefix="pg", dir="/tmp"))
    if os.getuid() == 0:
        nobody = pwd.getpwnam("nobody")
        os.chown(root, nobody.pw_uid, nobody.pw_gid)
    data, log, port = root / "data", root / "postgres.log", free_port()
    run = {"check": True, "capture_output": True, "text": True, "timeout": 120, "cwd": root}
    subprocess.run(
        _as_owner([str(bindir / "initdb"), "-D", str(data), "-U", "mlflow", "--auth=trust", "--no-sync", "-E", "UTF8"]),
        **run,
    )
    options = f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c fsync=off -c synchronous_commit=off"
    subprocess.run(
        _as_owner([str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-o", options, "start"]), **run
    )
    try:
        subprocess.run([str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "mlflow", "mlflow"], **run)
        # psycopg2 named explicitly: newer SQLAlchemy defaults to psycopg 3, which is not installed.
        yield f"postgresql+psycopg2://mlflow@127.0.0.1:{port}/mlflow", log
    finally:
        subprocess.run(
            _as_owner([str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"]),
            capture_output=True,
            timeout=60,
            cwd=root,
        )
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def pg_mlflow(postgres: tuple[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """(URI, log) of an ``mlflow server`` whose backend store is that PostgreSQL."""
    root = tmp_path_factory.mktemp("pg-mlflow")
    proc, info = start_server(root, backend_store_uri=postgres[0])
    try:
        yield info.uri, root / "server.log"
    finally:
        stop_server(proc)


STUDY = """\
name: {name}
stages:
  chatty:
    step: tests.toy_steps:chatty
    params: {{n_steps: {n_steps}, width: {width}, barrier_dir: "{barrier}", parties: {n}, salt: {salt}}}
    grid: {{i: {grid}}}
    resources: {{cpus: 0.25}}
"""


def test_eight_concurrent_trials_log_through_a_postgres_backed_server(
    pg_mlflow: tuple[str, Path], postgres: tuple[str, Path], tmp_path: Path
) -> None:
    uri, server_log = pg_mlflow
    salt = uuid.uuid4().hex[:8]
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    study_file = tmp_path / "chatty.yaml"
    study_file.write_text(
        STUDY.format(
            name=f"toy-pg-{salt}",
            n_steps=N_STEPS,
            width=WIDTH,
            barrier=barrier,
            n=N_TRIALS,
            grid=list(range(N_TRIALS)),
            salt=salt,
        )
    )
    out = run_sweep(load_study(study_file), tracking_uri=uri, runs_root=tmp_path / "runs", console=Console(width=160))
    assert out.exit_code == 0 and out.ran == N_TRIALS
    assert len(list(barrier.glob("arrived-*"))) == N_TRIALS  # all eight were running at once

    client = MlflowClient(uri)
    for rec in out.records:
        run = client.get_run(rec.run_id)
        assert run.info.status == "FINISHED"
        assert set(run.data.metrics) == {f"m{j}" for j in range(WIDTH)} | {"step_seconds"}
        for j in range(WIDTH):
            history = sorted((m.step, m.value) for m in client.get_metric_history(rec.run_id, f"m{j}"))
            assert history == [(s, float(s * WIDTH + j)) for s in range(N_STEPS)]  # nothing lost, nothing twice
    logs = server_log.read_text(errors="replace") + postgres[1].read_text(errors="replace")
    assert not [w for w in LOCK_WORDS if w.lower() in logs.lower()]

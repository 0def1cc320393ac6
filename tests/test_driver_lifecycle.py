"""A sweep driver's life with the real parts: one driver per sweep and runs dir, signals, kill -9.

Every driver here is a real ``ablations sweep`` process in its own session, on an embedded MLflow server
over a temp runs dir, with its own local Ray. What it left behind is found by that session (Ray's
processes) and by the runs dir in a command line (the MLflow server and its watchdog): only processes
these tests started, and only those are killed when a test fails. Synchronisation is by files (the
``gated`` toy step announces itself and parks until its ``go`` file exists), never by sleeps.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
from ablations.processes import alive, process_start
from ablations.server import embedded_server, healthy
from ablations.sweeplock import proven_dead, this_driver
from ablations.track import TAG_DRIVER, Tracker
from mlflow import MlflowClient

from tests.test_faults import GATED

TRIALS, HOLD = 4, 2
"""The study ``GATED`` of the fault tests: trials ``work[i=0..3]``, one at a time; trial 2 parks on ``go``."""
ABLATIONS = str(Path(sys.executable).parent / "ablations")
SERVER_GONE_S = 30.0
"""How long the MLflow server and its watchdog may outlive their last user's death (a poll is 1 s)."""
LEFT_BEHIND_S = 180.0
"""How long a killed driver's Ray may take to go: its agents notice the raylet's death at once, then try to
report its logs to the (dead) GCS for about a minute before they exit (measured here: 60 to 90 s)."""


class Driver:
    """``ablations sweep`` of a gated study on ``runs``, each process in its own session, output in a log file."""

    def __init__(self, tmp: Path, runs: Path, env: dict[str, str], *, name: str, tag: str) -> None:
        self.sig, self.log = tmp / f"signals-{tag}", tmp / f"{tag}.log"
        self.sig.mkdir(exist_ok=True)
        self.study = tmp / f"{tag}.yaml"
        self.study.write_text(GATED.format(name=name, sig=self.sig, salt=uuid.uuid4().hex[:8]))
        self.command = [ABLATIONS, "sweep", str(self.study), "--runs-dir", str(runs)]
        self.env = env
        self.procs: list[subprocess.Popen] = []
        self.proc = self.spawn()

    def spawn(self, log: Path | None = None) -> subprocess.Popen:
        """The same command again (another driver of the same sweep, or a rerun)."""
        with open(log or self.log, "ab") as out:
            # A driver started from a terminal gets Ctrl-C; one started by a background job inherits SIGINT
            # ignored (POSIX), which Python keeps: reset it so the SIGINT case tests the driver, not the shell.
            self.procs.append(
                subprocess.Popen(
                    self.command,
                    env=self.env,
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                    preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                )
            )
        return self.procs[-1]

    def parked(self, timeout_s: float = 240.0) -> None:
        """Wait until trial HOLD runs (and parks): the server, Ray and the runs exist by then."""
        deadline = time.monotonic() + timeout_s
        while not (self.sig / f"started-{HOLD}").exists():
            assert self.proc.poll() is None, self.output()
            assert time.monotonic() < deadline, f"trial {HOLD} never started:\n{self.output()}"
            time.sleep(0.1)

    def go(self) -> None:
        (self.sig / "go").write_text("")

    def output(self, log: Path | None = None) -> str:
        return (log or self.log).read_text(errors="replace")


def sweep_env(env: dict[str, str]) -> dict[str, str]:
    """The CLI's environment without the session's tracking server: the runs dir's embedded one is used."""
    return {k: v for k, v in env.items() if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS")}


def left_behind(*, session: int, marker: str) -> list[str]:
    """Live processes of ``session`` or with ``marker`` (a temp runs dir) in their command line."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] != "Z" and (int(fields[3]) == session or marker in cmd):
            found.append(f"{entry.name} {cmd[:160]}")
    return found


def wait_nothing_left(*, session: int, marker: str, timeout_s: float = LEFT_BEHIND_S) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while (found := left_behind(session=session, marker=marker)) and time.monotonic() < deadline:
        time.sleep(0.5)
    return found


@contextlib.contextmanager
def cleanup(drivers: list[Driver], marker: str) -> Iterator[None]:
    """Whatever a failed test leaves: these drivers' sessions and this runs dir's server, killed."""
    try:
        yield
    finally:
        for proc in [p for d in drivers for p in d.procs]:
            for pid in [int(p.split()[0]) for p in left_behind(session=proc.pid, marker=marker)]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)


def trial_runs(runs: Path, name: str) -> tuple[list, list]:
    """(trial runs, parent runs) of sweep ``name``, read from the runs dir's database (no server left)."""
    client = MlflowClient(tracking_uri=f"sqlite:///{runs / 'mlflow.db'}")
    exp = client.get_experiment_by_name(name).experiment_id
    found = client.search_runs([exp], max_results=1000)
    return (
        [r for r in found if r.data.tags.get("ablations.role") == "trial"],
        [r for r in found if r.data.tags.get("ablations.role") == "sweep"],
    )


def test_second_driver_of_one_sweep_is_refused_naming_the_holder(tmp_path: Path, subprocess_env: dict) -> None:
    runs, name = tmp_path / "runs", f"toy-two-drivers-{uuid.uuid4().hex[:6]}"
    first = Driver(tmp_path, runs, sweep_env(subprocess_env), name=name, tag="first")
    with cleanup([first], str(runs)):
        first.parked()
        second = first.spawn(tmp_path / "second.log")  # the same study file, the same runs dir
        assert second.wait(timeout=180) == 2, first.output(tmp_path / "second.log")
        out = first.output(tmp_path / "second.log")
        assert f"is already being run on {runs} by pid {first.proc.pid} on host {os.uname().nodename}" in out, out
        assert "Traceback" not in out
        first.go()
        assert first.proc.wait(timeout=240) == 0, first.output()
        assert wait_nothing_left(session=first.proc.pid, marker=str(runs)) == []
    trials, parents = trial_runs(runs, name)
    # Every trial once: the refused driver created no run and killed none of the first one's.
    assert sorted((r.info.run_name, r.info.status) for r in trials) == [
        (f"work[i={i},seed=0]", "FINISHED") for i in range(TRIALS)
    ]
    assert [p.info.status for p in parents] == ["FINISHED"]
    assert sorted((first.sig / "completions.txt").read_text().split()) == [str(i) for i in range(TRIALS)]


def test_different_sweeps_share_the_server_and_the_last_to_end_stops_it(tmp_path: Path, subprocess_env: dict) -> None:
    runs = tmp_path / "runs"
    starter = Driver(tmp_path, runs, sweep_env(subprocess_env), name=f"toy-starter-{uuid.uuid4().hex[:6]}", tag="a")
    with cleanup([starter], str(runs)):
        starter.parked()
        server = json.loads((runs / "server.json").read_text())
        other = Driver(tmp_path, runs, sweep_env(subprocess_env), name=f"toy-other-{uuid.uuid4().hex[:6]}", tag="b")
        with cleanup([other], str(runs)):
            other.parked()
            starter.go()
            assert starter.proc.wait(timeout=240) == 0, starter.output()
            # The driver that started the server has ended; the other still uses it.
            assert alive(server["pid"]) and healthy(f"http://{server['host']}:{server['port']}")
            other.go()
            assert other.proc.wait(timeout=240) == 0, other.output()
            assert "Traceback" not in other.output()
            assert wait_nothing_left(session=other.proc.pid, marker=str(runs)) == []
    assert not alive(server["pid"]) and not (runs / "server.json").exists()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_ends_the_sweep_interrupted_with_its_runs_killed(
    tmp_path: Path, subprocess_env: dict, signum: signal.Signals
) -> None:
    runs, name = tmp_path / "runs", f"toy-signal-{uuid.uuid4().hex[:6]}"
    d = Driver(tmp_path, runs, sweep_env(subprocess_env), name=name, tag="d")
    with cleanup([d], str(runs)):
        d.parked()
        worker = int((d.sig / f"started-{HOLD}").read_text())
        d.proc.send_signal(signum)
        assert d.proc.wait(timeout=120) == 130, d.output()
        assert "interrupted" in d.output() and "Traceback" not in d.output(), d.output()
        assert wait_nothing_left(session=d.proc.pid, marker=str(runs)) == []
        assert not alive(worker)
    trials, parents = trial_runs(runs, name)
    status = sorted((r.info.run_name, r.info.status) for r in trials)
    assert status == [
        ("work[i=0,seed=0]", "FINISHED"),
        ("work[i=1,seed=0]", "FINISHED"),
        ("work[i=2,seed=0]", "KILLED"),
    ]
    (killed,) = [r for r in trials if r.info.status == "KILLED"]
    assert "interrupted" in killed.data.tags["ablations.error"]
    assert [p.info.status for p in parents] == ["KILLED"]


def test_sigkill_of_the_driver_leaves_nothing_and_the_rerun_takes_over(tmp_path: Path, subprocess_env: dict) -> None:
    runs, name = tmp_path / "runs", f"toy-sigkill-{uuid.uuid4().hex[:6]}"
    d = Driver(tmp_path, runs, sweep_env(subprocess_env), name=name, tag="d")
    with cleanup([d], str(runs)):
        d.parked()
        server = json.loads((runs / "server.json").read_text())
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(timeout=30)
        started = time.monotonic()
        assert wait_nothing_left(session=-1, marker=str(runs), timeout_s=SERVER_GONE_S) == []
        assert not alive(server["pid"]) and not (runs / "server.json").exists()
        print(f"the killed driver's MLflow server and watchdog gone in {time.monotonic() - started:.1f} s")
        assert wait_nothing_left(session=d.proc.pid, marker=str(runs)) == []
        print(f"everything of the killed driver gone in {time.monotonic() - started:.1f} s")

        d.go()
        killed = d.proc.pid
        d.proc = d.spawn()  # the same command again: it takes the dead driver's lock over
        assert d.proc.wait(timeout=300) == 0, d.output()
        out = d.output()
        assert f"took over the sweep's lock from pid {killed} on {os.uname().nodename}" in out, out
        assert "1 left running by a stopped driver will rerun" in out
        assert "reused 2 finished trials, ran 2, failed 0" in out
        assert wait_nothing_left(session=d.proc.pid, marker=str(runs)) == []
    trials, _ = trial_runs(runs, name)
    assert sorted((r.info.run_name, r.info.status) for r in trials) == [
        ("work[i=0,seed=0]", "FINISHED"),
        ("work[i=1,seed=0]", "FINISHED"),
        ("work[i=2,seed=0]", "FINISHED"),
        ("work[i=2,seed=0]", "KILLED"),
        ("work[i=3,seed=0]", "FINISHED"),
    ]


def test_only_runs_of_drivers_proven_dead_are_marked_killed(tmp_path: Path, mlflow_server: str) -> None:
    tracker = Tracker(mlflow_server)
    exp = tracker.experiment_id(f"toy-stale-{uuid.uuid4().hex[:6]}")
    parent = tracker.client.create_run(exp, run_name="parent").info.run_id
    me = this_driver(tmp_path / "runs")
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    try:
        elsewhere = replace(me, runs_root=str(tmp_path / "other-runs"))
        drivers = {
            "untagged": None,  # a version that did not tag its runs: as before, taken for dead
            "same runs dir": replace(me, pid=live.pid, start=process_start(live.pid)),  # it held our lock
            "here, exited": replace(elsewhere, pid=gone.pid),
            "here, alive": replace(elsewhere, pid=live.pid, start=process_start(live.pid)),
            "here, pid reused": replace(elsewhere, pid=live.pid, start=1),  # the pid now names another process
            "another host": replace(elsewhere, host=f"not-{me.host}", pid=gone.pid),
        }
        ids = {}
        for what, driver in drivers.items():
            tags = {"mlflow.parentRunId": parent, **({TAG_DRIVER: driver.tag()} if driver else {})}
            ids[what] = tracker.client.create_run(exp, run_name=what, tags=tags).info.run_id
        killed, spared = tracker.kill_stale_children(parent, exp, proven_dead=lambda tag: proven_dead(tag, me=me))
    finally:
        live.kill()
        live.wait()
    assert killed == 4 and sorted(r.info.run_name for r in spared) == ["another host", "here, alive"]
    status = {what: tracker.client.get_run(run_id).info.status for what, run_id in ids.items()}
    assert status == {
        "untagged": "KILLED",
        "same runs dir": "KILLED",
        "here, exited": "KILLED",
        "here, pid reused": "KILLED",
        "here, alive": "RUNNING",
        "another host": "RUNNING",
    }


ORPHAN = """\
import json, os, sys
from dataclasses import asdict
from pathlib import Path
from ablations.server import start_server
root = Path(sys.argv[1])
proc, info = start_server(root)
(root / "server.json").write_text(json.dumps(asdict(info)))  # as every version records its server
print(info.pid, flush=True)
os._exit(0)  # gone without stopping it, as a driver killed by kill -9 is
"""


def test_an_orphaned_server_is_adopted_then_stopped_by_its_last_user(tmp_path: Path) -> None:
    # (A server whose starter still owns it, as `ablations ui` does, is left running by the sweeps that use
    # it: tests/test_cli_ui_replay.py.)
    root = tmp_path / "runs"
    orphan = int(
        subprocess.run(
            [sys.executable, "-c", ORPHAN, str(root)], capture_output=True, text=True, check=True, timeout=180
        ).stdout.split()[-1]
    )
    try:
        with embedded_server(root) as info:
            assert info.pid == orphan  # reused, not a second server on the same database
        assert wait_nothing_left(session=-1, marker=str(root), timeout_s=SERVER_GONE_S) == []
        assert not (root / "server.json").exists()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(orphan, signal.SIGKILL)

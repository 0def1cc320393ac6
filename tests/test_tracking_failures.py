"""A tracking server whose artifact store refuses writes (read-only, full): the sweep fails fast and says why.

A real ``mlflow server`` of this test's own, its artifact root made read-only while it runs (a read-only
bind mount as root, which is what a read-only volume gives: EROFS; chmod otherwise: EACCES), and the
real CLI in a subprocess with a hard timeout. Before the fix every refused upload was retried for about
four minutes, the driver crashed with a traceback, its runs stayed RUNNING and the cause was only in the
server's log.
"""

from __future__ import annotations

import contextlib
import os
import signal
import stat
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from ablations.server import embedded_server
from mlflow import MlflowClient

from tests.toy_steps import wait_for

SWEEP_TIMEOUT_S = 150
"""Generous for Ray's start on two busy cores; the old client alone retried one refused file longer."""

STUDY = """\
name: {name}
stages:
  work:
    step: tests.toy_steps:gated
    params: {{i: 0, hold: 0, signal_dir: "{sig}", salt: {salt}}}
  after:
    step: tests.toy_steps:summarize
    needs: [work]
    params: {{salt: {salt}}}
"""


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """This test's own server over ``<tmp>/runs`` (recorded in its server.json, as a sweep's is)."""
    root = tmp_path / "runs"
    with embedded_server(root) as info:
        yield info.uri, root


def make_read_only(path: Path) -> tuple[str, Callable[[], None]]:
    """Make ``path`` read-only for the server; returns the error it will meet and how to undo it."""
    if os.geteuid() != 0:
        dirs = [path, *(p for p in path.rglob("*") if p.is_dir())]
        for d in dirs:
            d.chmod(d.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))

        def restore() -> None:
            for d in dirs:
                d.chmod(d.stat().st_mode | stat.S_IWUSR)

        return "Permission denied", restore

    # root writes through any chmod: mount the directory over itself, read-only.
    def mount(*args: str) -> bool:
        return subprocess.run(["mount", *args], capture_output=True, check=False).returncode == 0

    def unmount() -> None:
        subprocess.run(["umount", str(path)], capture_output=True, check=False)

    if not mount("--bind", str(path), str(path)):
        pytest.skip("running as root without the right to mount: cannot make a directory read-only")
    if not mount("-o", "remount,bind,ro", str(path)):
        unmount()
        pytest.skip("could not remount a bind mount read-only")
    return "Read-only file system", unmount


def _study(tmp_path: Path, *, prefix: str) -> tuple[str, Path, Path, Path]:
    """A study of its own name (nothing reused): its name, signal dir, file, and where the sweep logs."""
    name = f"{prefix}-{uuid.uuid4().hex[:8]}"
    sig = tmp_path / "signals"
    sig.mkdir()
    study_file = tmp_path / "study.yaml"
    study_file.write_text(STUDY.format(name=name, sig=sig, salt=name.rsplit("-", 1)[1]))
    return name, sig, study_file, tmp_path / "sweep.log"


def _sweep(study_file: Path, *, uri: str, root: Path, env: dict[str, str], log: Path) -> subprocess.Popen:
    ablations = str(Path(sys.executable).parent / "ablations")
    command = [ablations, "sweep", str(study_file), "--tracking-uri", uri, "--runs-dir", str(root)]
    with open(log, "wb") as out:
        return subprocess.Popen(command, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def _finish(proc: subprocess.Popen, log: Path) -> str:
    """Wait for the sweep (killing it and its Ray past the timeout); its output, one line per message."""
    try:
        proc.wait(timeout=SWEEP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the sweep was still running {SWEEP_TIMEOUT_S} s on:\n{log.read_text()[-3000:]}")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    return log.read_text()


def _flat(text: str) -> str:
    """The console wraps long lines; compare messages without the wrapping."""
    return " ".join(text.split())


def test_a_store_that_turns_read_only_fails_the_trial_in_seconds_with_the_reason(
    tmp_path: Path, server: tuple[str, Path], subprocess_env: dict[str, str]
) -> None:
    uri, root = server
    name, sig, study_file, log = _study(tmp_path, prefix="toy-ro-store")
    proc = _sweep(study_file, uri=uri, root=root, env=subprocess_env, log=log)
    undo = None
    try:
        wait_for(sig / "started-0", timeout_s=SWEEP_TIMEOUT_S)  # the sweep opened; its trial is running
        reason, undo = make_read_only(root / "artifacts")
        refused_at = time.time()
        (sig / "go").write_text("")  # the trial now returns, and its result.json is refused
        out = _finish(proc, log)
        ended_in_s = time.time() - refused_at
    finally:
        if undo is not None:
            undo()
    flat = _flat(out)
    assert proc.returncode == 1, out
    assert "Traceback" not in out, out
    assert "failed: work[seed=0]: " in flat and reason in flat
    assert "skipped: after[seed=0] because work[seed=0] failed" in flat
    assert f"error: the tracking server refused to store artifacts: the tracking server {uri} refused" in flat

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(name).experiment_id
    runs = {r.info.run_name: r for r in client.search_runs([exp], max_results=100)}
    assert {n: r.info.status for n, r in runs.items()} == {
        name: "FAILED",
        "work[seed=0]": "FAILED",
        "after[seed=0]": "KILLED",
    }
    work = runs["work[seed=0]"]
    failed_in_s = work.info.end_time / 1000 - refused_at
    print(
        f"read-only store: trial FAILED {failed_in_s:.1f} s after the store turned read-only, "
        f"sweep ended after {ended_in_s:.1f} s"
    )
    assert failed_in_s < 60
    assert reason in work.data.tags["ablations.error"] and "result.json" in work.data.tags["ablations.error"]
    assert reason in work.data.tags["mlflow.note.content"]  # the run's description, seen in the UI
    kept = Path(work.data.tags["ablations.error_file"])
    assert kept == root / "errors" / f"{work.info.run_id}.txt" and reason in kept.read_text()
    assert str(kept) in flat
    # What the step returned is not lost with its result.json.
    assert (root / "results" / f"{work.info.run_id}.json").read_text().replace(" ", "").replace("\n", "") == '{"i":0}'
    assert "trials.json could not be stored" in runs[name].data.tags["ablations.error"]


def test_a_read_only_store_stops_the_sweep_before_any_trial_with_one_message(
    tmp_path: Path, server: tuple[str, Path], subprocess_env: dict[str, str]
) -> None:
    uri, root = server
    name, sig, study_file, log = _study(tmp_path, prefix="toy-ro-start")
    reason, undo = make_read_only(root / "artifacts")
    try:
        started = time.time()
        proc = _sweep(study_file, uri=uri, root=root, env=subprocess_env, log=log)
        out = _finish(proc, log)
        print(f"read-only store at start: the sweep ended after {time.time() - started:.1f} s")
    finally:
        undo()
    flat = _flat(out)
    assert proc.returncode == 1, out
    assert "Traceback" not in out, out
    assert f"error: the tracking server {uri} refused to store artifact " in flat, out
    assert reason in flat and "trials.json" in flat and "No trial was started" in flat
    assert not (sig / "started-0").exists()

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(name).experiment_id
    runs = client.search_runs([exp], max_results=100)
    assert [(r.info.run_name, r.info.status) for r in runs] == [(name, "FAILED")]  # no trial run, none RUNNING
    assert reason in runs[0].data.tags["ablations.error"]

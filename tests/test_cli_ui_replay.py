"""``ablations ui`` serves the runs dir on loopback and sweeps reuse it; ``replay`` fetches real .rrd files."""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from pathlib import Path

import pytest
from ablations.cli import main
from ablations.record import verify_rrd, viewer_launch
from ablations.server import free_port, healthy, port_is_free

EPISODES = """\
name: {name}
stages:
  record:
    step: tests.toy_steps:record_episode
    params: {{n: 2, salt: {salt}}}
"""


class Lines:
    """Reads a subprocess's stdout on a thread so that tests can wait for a line with a deadline."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.q, self.seen = proc, queue.Queue(), []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.q.put(line)

    def wait_for(self, pattern: str, timeout_s: float = 90.0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.5)
            except queue.Empty:
                if self.proc.poll() is not None and self.q.empty():
                    break
                continue
            self.seen.append(line)
            if m := re.search(pattern, line):
                return m
        raise AssertionError(f"no line matching {pattern!r}; got: {''.join(self.seen)}")


def http_status(url: str) -> int:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status


def spawn(args: list[str], env: dict[str, str]) -> subprocess.Popen:
    env = dict(env)
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.Popen(
        [sys.executable, "-m", "ablations.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise


def write_study(tmp_path: Path) -> tuple[Path, str]:
    salt = uuid.uuid4().hex[:8]
    name = f"toy-episodes-{salt}"
    path = tmp_path / "episodes.yaml"
    path.write_text(EPISODES.format(name=name, salt=salt))
    return path, name


def test_ui_serves_runs_dir_and_sweeps_and_replay_reuse_it(
    tmp_path: Path,
    ray_session: None,
    subprocess_env: dict[str, str],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    runs = tmp_path / "runs"
    port = free_port()
    ui = spawn(["ui", "--runs-dir", str(runs), "--port", str(port)], subprocess_env)
    try:
        url = Lines(ui).wait_for(r"MLflow UI of .*: (http://127\.0\.0\.1:\d+)").group(1)
        assert url == f"http://127.0.0.1:{port}"
        assert http_status(url + "/") == 200
        record = json.loads((runs / "server.json").read_text())
        assert record["host"] == "127.0.0.1" and record["port"] == port

        # A second `ui` on the same runs dir points at the running one.
        assert main(["ui", "--runs-dir", str(runs)]) == 0
        assert f"already served at {url}" in capsys.readouterr().out

        # A sweep with no tracking URI uses the embedded server of its runs dir: this one, left running.
        study, name = write_study(tmp_path)
        assert main(["sweep", str(study), "--runs-dir", str(runs)]) == 0
        out = capsys.readouterr().out
        run_id = re.search(r"ablations replay ([0-9a-f]{32})", out).group(1)
        assert json.loads((runs / "server.json").read_text()) == record and healthy(url)
        assert list((runs / "artifacts").rglob("ep1.rrd")), "artifacts are proxied into the runs dir"

        assert main(["replay", run_id, "--print-path", "--runs-dir", str(runs)]) == 0
        path = Path(capsys.readouterr().out.strip())
        assert path.name == "ep0.rrd" and path.is_relative_to(runs / "cache" / run_id)
        verify_rrd(path)
        assert main(["replay", run_id, "--episode", "1", "--no-open", "--runs-dir", str(runs)]) == 0
        assert Path(capsys.readouterr().out.strip()).name == "ep1.rrd"

        assert main(["replay", run_id, "--episode", "2", "--print-path", "--runs-dir", str(runs)]) == 2
        assert "has 2 episodes (0..1)" in capsys.readouterr().err
        assert main(["replay", "0" * 32, "--print-path", "--runs-dir", str(runs)]) == 2
        assert "no run" in capsys.readouterr().err
        assert main(["runs", name, "--runs-dir", str(runs)]) == 0
        assert "record[seed=0]" in capsys.readouterr().out

        # The web viewer, bound to loopback, serves the recording.
        web_port, grpc_port = free_port(), free_port()
        launch = viewer_launch(path, web=True, port=web_port, grpc_port=grpc_port)
        assert launch.command[-1] == str(path) and "127.0.0.1" in launch.command
        viewer = spawn(["replay", run_id, "--web", "--port", str(web_port), "--runs-dir", str(runs)], subprocess_env)
        try:
            viewer_url = Lines(viewer).wait_for(r"rerun web viewer for .*: (http://127\.0\.0\.1:\S+)").group(1)
            assert viewer_url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp")
            deadline = time.monotonic() + 30
            while port_is_free(web_port) and time.monotonic() < deadline:
                time.sleep(0.2)
            assert http_status(f"http://127.0.0.1:{web_port}/") == 200
        finally:
            stop(viewer)
    finally:
        code = stop(ui)
    assert code == 130
    assert not (runs / "server.json").exists()
    assert not healthy(url) and port_is_free(port)


def test_sweep_starts_and_stops_its_own_server(
    tmp_path: Path, ray_session: None, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    runs = tmp_path / "runs"
    study, name = write_study(tmp_path)
    assert main(["sweep", str(study), "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    # every hint names the runs dir, so that pasting it finds these runs
    assert f"ablations ui --runs-dir {runs}" in out and f"ablations runs {name} --runs-dir {runs}" in out
    assert re.search(rf"ablations replay [0-9a-f]{{32}} --runs-dir {re.escape(str(runs))}", out), out
    assert (runs / "mlflow.db").is_file() and list((runs / "artifacts").rglob("ep0.rrd"))
    assert not (runs / "server.json").exists()
    port = int(re.findall(r"Uvicorn running on http://127\.0\.0\.1:(\d+)", (runs / "server.log").read_text())[-1])
    assert port_is_free(port)
    assert main(["runs", "anything", "--runs-dir", str(tmp_path / "empty")]) == 2
    assert "no runs under" in capsys.readouterr().err
    assert not (tmp_path / "empty").exists()

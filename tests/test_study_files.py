"""Hostile and careless study files and runs dirs (issue 18, items 7 and 9), through the real CLI.

Each bad input must end in one line naming the file, field or value and what is allowed, exit 2, no
traceback, before the tracking server or Ray starts (the runs dir, which the embedded server would make,
never appears) and without touching what is already there. And a study that says nothing about retries
gets its lost workers retried, while an exception its step raises fails the trial at once.
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import textwrap
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from ablations.cli import main
from ablations.spec import DEFAULT_MAX_TRIALS, DEFAULT_RETRIES, load_study
from ablations.studyfile import MAX_DEPTH
from ablations.sweep import run_sweep
from ablations.track import FAILED, FINISHED
from rich.console import Console

from tests.toy_steps import wait_for

ABLATIONS = str(Path(sys.executable).parent / "ablations")


def alias_bomb(levels: int) -> str:
    """The billion-laughs study: each level a list of nine aliases of the one before (~50 bytes a level)."""
    lines = ["name: bomb", 'l0: &l0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    lines += [f"l{i}: &l{i} [{','.join([f'*l{i - 1}'] * 9)}]" for i in range(1, levels)]
    return (
        "\n".join([*lines, f"stages: {{a: {{step: 'tests.toy_steps:summarize', params: {{salt: *l{levels - 1}}}}}}}"])
        + "\n"
    )


def test_alias_bomb_is_refused_in_under_a_second(tmp_path: Path, subprocess_env: dict[str, str]) -> None:
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(alias_bomb(9))  # 9^9 = 387 million strings once expanded
    assert len(bomb.read_bytes()) < 600
    # In a subprocess with a deadline: without the bounded loader this runs for minutes and gigabytes.
    probe = (
        "import time; from ablations.spec import load_study, SpecError\n"
        f"t = time.perf_counter()\ntry:\n    load_study({str(bomb)!r})\nexcept SpecError as e:\n"
        "    print(f'{time.perf_counter() - t:.4f}'); print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], env=subprocess_env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    seconds, message = out.stdout.splitlines()
    assert float(seconds) < 1.0, seconds
    assert message.startswith(f"{bomb}:6: ") and "more than 50000 values once its aliases are expanded" in message


STUDY = """\
name: {name}
stages:
  a:
    step: {step}
    params: {params}
"""


def study_text(*, step: str = "tests.toy_steps:summarize", params: str = "{salt: x}", name: str = "bad") -> str:
    return STUDY.format(name=name, step=step, params=params)


LATIN1 = study_text().encode().replace(b"salt: x", b"salt: caf\xe9")  # café saved as Latin-1
# (id, file contents, what the one line must say)
BAD_FILES: list[tuple[str, bytes, list[str]]] = [
    ("alias bomb", alias_bomb(9).encode(), [":6: ", "more than 50000 values", "alias"]),
    (
        "deep flow nesting",
        study_text(params="{salt: " + "[" * 5000 + "]" * 5000 + "}").encode(),
        [":5: ", f"nested deeper than {MAX_DEPTH} levels"],
    ),
    (
        "deep block nesting",
        (study_text(params="") + "".join(" " * (i + 6) + f"k{i}:\n" for i in range(600))).encode(),
        [":34: ", f"nested deeper than {MAX_DEPTH} levels"],
    ),
    ("recursive alias", study_text(params="&p {salt: x, again: *p}").encode(), [":5: ", "recursive"]),
    ("not UTF-8", LATIN1, [f"not UTF-8: byte 0xe9 at byte offset {LATIN1.index(0xE9)} (line 5, column 23)"]),
    (
        "os:system",
        study_text(step="os:system", params="{}").encode(),
        [":4: stages.a.step: os:system: ", "module 'os' is not this project's", "step_modules"],
    ),
    (
        "builtins:exec",
        study_text(step="builtins:exec", params="{}").encode(),
        [":4: stages.a.step: builtins:exec: ", "module 'builtins' is not this project's"],
    ),
    (
        "first parameter not ctx",
        study_text(step="tests.toy_steps:announce", params="{text: hi}").encode(),
        [":4: stages.a.step: ", "its first parameter is 'path'", "step(ctx, ...)"],
    ),
    (
        "a million trials",
        (
            study_text()
            .replace(
                "params: {salt: x}",
                "grid: {salt: [" + ",".join(map(str, range(1000))) + "], i: [" + ",".join(map(str, range(1000))) + "]}",
            )
            .replace("summarize", "noop")
        ).encode(),
        ["stages.a.grid: the study would plan 1000000 trials", f"at most max_trials = {DEFAULT_MAX_TRIALS}"],
    ),
]


@pytest.mark.parametrize(("content", "words"), [b[1:] for b in BAD_FILES], ids=[b[0] for b in BAD_FILES])
def test_bad_study_file_is_one_line_exit_2_before_anything_starts(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    content: bytes,
    words: list[str],
) -> None:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)  # so a sweep would start its embedded server
    study = tmp_path / "study.yaml"
    study.write_bytes(content)
    runs = tmp_path / "runs"
    capsys.readouterr()
    assert main(["sweep", str(study), "--runs-dir", str(runs)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {study}"), err
    for word in words:
        assert word in err, err
    assert not runs.exists()  # neither the tracking server nor Ray got as far as the runs dir


def test_a_module_outside_the_project_is_not_imported_unless_listed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    outside = tmp_path / "lib"
    outside.mkdir()
    module = f"outside_steps_{uuid.uuid4().hex[:8]}"
    marker = tmp_path / "imported"
    (outside / f"{module}.py").write_text(
        f"from pathlib import Path\nPath({str(marker)!r}).write_text('side effect')\n"
        "SCALES = ('smoke',)\n"
        "def step(ctx, n: int = 1) -> dict:\n    return {'n': n}\n"
    )
    monkeypatch.syspath_prepend(str(outside))
    text = study_text(step=f"{module}:step", params="{n: 2}")
    path = tmp_path / "outside.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"stages\.a\.step: {module}:step: module '{module}' is not this project's"):
        load_study(path)
    assert not marker.exists()  # refused before its import could run anything
    path.write_text(text + f"step_modules: [{module}]\n")
    assert load_study(path).stages["a"].step == f"{module}:step"  # listed: trusted, imported, checked
    assert marker.read_text() == "side effect"


def test_max_trials_is_configurable_and_counts_upstream_combinations(tmp_path: Path) -> None:
    text = """\
    name: capped
    max_trials: {cap}
    seeds: [0, 1]
    stages:
      a: {{step: "tests.toy_steps:noop", grid: {{i: [0, 1, 2]}}}}
      b: {{step: "tests.toy_steps:noop", needs: [a], grid: {{i: [0, 1]}}}}
    """
    path = tmp_path / "capped.yaml"
    path.write_text(textwrap.dedent(text.format(cap=18)))
    from ablations.plan import build_plan

    assert len(build_plan(load_study(path))) == 18  # 2 seeds x 3, then those 6 x 2
    path.write_text(textwrap.dedent(text.format(cap=17)))
    with pytest.raises(
        ValueError,
        match=r"stages\.b\.grid: the study would plan 18 trials \(6 before this stage "
        r"and 12 of its own: 6 upstream combinations or seeds x 2 grid points\); "
        r"at most max_trials = 17",
    ):
        build_plan(load_study(path))


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A directory every user can read: the CLI may run as another user, and pytest's tmp dirs are 0700."""
    path = Path(tempfile.mkdtemp(prefix="ablations-runs-dir-"))
    path.chmod(0o755)
    try:
        yield path
    finally:
        for p in (path, *path.rglob("*")):
            if p.is_dir():
                p.chmod(stat.S_IRWXU)
        shutil.rmtree(path)


def _sweep_cli(
    study: Path, runs_dir: Path, env: dict[str, str], *, read_only: bool = False
) -> subprocess.CompletedProcess:
    """``ablations sweep`` in a subprocess; ``read_only``: with ``runs_dir`` on a read-only mount, in a mount
    namespace of its own (root writes through any mode bits; the mount goes away with the process)."""
    env = {k: v for k, v in env.items() if k != "MLFLOW_TRACKING_URI"}
    command = [ABLATIONS, "sweep", str(study), "--runs-dir", str(runs_dir)]
    if read_only:
        command = [
            "unshare",
            "--mount",
            "--propagation",
            "private",
            "sh",
            "-c",
            'mount --bind "$1" "$1" && mount -o remount,ro,bind "$1" && shift && exec "$@"',
            "sh",
            str(runs_dir),
            *command,
        ]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)


def _one_line_exit_2(out: subprocess.CompletedProcess, *words: str) -> None:
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr and not out.stdout, out.stderr
    for word in words:
        assert word in out.stderr, out.stderr


def test_runs_dir_that_is_a_file_or_under_one_is_one_line_exit_2(
    shared_dir: Path, subprocess_env: dict[str, str]
) -> None:
    study = shared_dir / "good.yaml"
    study.write_text(study_text(name="runs-dir-file"))
    taken = shared_dir / "notes.txt"
    taken.write_text("already written")
    _one_line_exit_2(_sweep_cli(study, taken, subprocess_env), f"--runs-dir {taken}: a file is in the way")
    _one_line_exit_2(
        _sweep_cli(study, taken / "runs", subprocess_env),
        f"--runs-dir {taken / 'runs'}: cannot create it: Not a directory",
    )
    assert taken.read_text() == "already written"


def test_read_only_runs_dir_is_one_line_exit_2(shared_dir: Path, subprocess_env: dict[str, str]) -> None:
    study = shared_dir / "good.yaml"
    study.write_text(study_text(name="runs-dir-read-only"))
    runs = shared_dir / "runs"
    runs.mkdir()
    (runs / "mlflow.db").write_text("earlier runs")
    runs.chmod(0o555)
    # chmod binds everyone but root; as root, the runs dir is also mounted read-only (EROFS, as on a
    # read-only volume) for the CLI's process alone.
    as_root = os.geteuid() == 0
    _one_line_exit_2(
        _sweep_cli(study, runs, subprocess_env, read_only=as_root),
        f"--runs-dir {runs}: cannot write there: {'Read-only file system' if as_root else 'Permission denied'}",
    )
    assert (runs / "mlflow.db").read_text() == "earlier runs" and sorted(os.listdir(runs)) == ["mlflow.db"]


DEFAULT_RETRY = """\
name: {name}
stages:
  train:
    step: tests.toy_steps:checkpointed
    params: {{epochs: 4, hold_at: 2, signal_dir: "{sig}", salt: {salt}}}
  raises:
    step: tests.toy_steps:flaky_raise
    params: {{salt: {salt}}}
"""


@pytest.mark.usefixtures("ray_session")
def test_a_default_study_retries_a_lost_worker_but_not_an_exception(tmp_path: Path, mlflow_server: str) -> None:
    salt, sig, path = uuid.uuid4().hex[:8], tmp_path / "signals", tmp_path / "default.yaml"
    sig.mkdir()
    path.write_text(DEFAULT_RETRY.format(name=f"toy-default-retries-{salt}", sig=sig, salt=salt))
    study = load_study(path)  # no retries, no retry_exceptions: the defaults
    pid_file, killed = sig / f"{salt}-0.pid", threading.Event()

    def kill_the_worker() -> None:  # from a thread: run_sweep blocks this one until the sweep ends
        wait_for(pid_file, timeout_s=180)
        os.kill(int(pid_file.read_text()), signal.SIGKILL)
        killed.set()

    threading.Thread(target=kill_the_worker, daemon=True).start()
    out = run_sweep(study, tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160))
    by_stage = {r.stage: r for r in out.records}
    assert killed.wait(timeout=10) and out.exit_code == 1
    # The killed worker's trial ran again and resumed from its checkpoint; it is counted once.
    assert by_stage["train"].status == FINISHED, by_stage["train"].error
    assert by_stage["train"].result == {"epochs": 4, "attempts": 2, "resumed_from": 2}
    assert (sig / "completions.txt").read_text().split() == [f"{salt}-0"]
    # The step's own exception is not the cluster's fault: one attempt, the trial fails with it.
    assert by_stage["raises"].status == FAILED and "first attempt fails on purpose" in (by_stage["raises"].error or "")
    assert {s.retries for s in study.stages.values()} == {DEFAULT_RETRIES} and DEFAULT_RETRIES >= 1


RENAMED = """\
name: {name}
stages:
  samples:
    step: tests.toy_steps:make_data
    params: {{n: 3, salt: {salt}}}
  fit:
    step: tests.toy_steps:learn
    needs: {{data: samples}}
    params: {{lr: 0.5, salt: {salt}}}
  refit:
    step: tests.toy_steps:learn
    needs: {{data: samples, prior: fit}}
    params: {{lr: 0.1, salt: {salt}}}
"""


@pytest.mark.usefixtures("ray_session")
def test_a_step_reads_its_inputs_from_the_stages_the_study_maps_to_them(tmp_path: Path, mlflow_server: str) -> None:
    """Stage names are the study's own: ``learn`` reads ``ctx.upstream("data")`` from stage ``samples``."""
    salt = uuid.uuid4().hex[:8]
    path = tmp_path / "renamed.yaml"
    path.write_text(RENAMED.format(name=f"toy-renamed-{salt}", salt=salt))
    out = run_sweep(
        load_study(path), tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160)
    )
    by_stage = {r.stage: r for r in out.records}
    assert out.exit_code == 0, {s: r.error for s, r in by_stage.items()}
    fit, refit = by_stage["fit"].result, by_stage["refit"].result
    assert fit["data_stage"] == refit["data_stage"] == "samples"
    assert refit["loss"] == pytest.approx(fit["loss"] / 0.5 * 0.9 + fit["loss"])  # its prior is fit's loss

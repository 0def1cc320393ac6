"""Quiet logs: a sweep's log, read where it is not a terminal, holds what a user can act on and nothing else.

The log of a real `ablations sweep` subprocess (its stdout and stderr in a file) must hold no pybullet
banner (``pybullet build time``, ``argv[0]=``, once per actor before), no ANSI colour code, no Ray Data
banner and no error-level ``core_worker.cc`` line for a normal shutdown. The study is the smallest that
has every source of that noise: pybullet worlds in a trial, in a pool of evaluation actors (``bank``)
and in Ray Data's labelling actors (``scene_blocks``, a step defined below).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from grasping.sim import SimConfig
from grasping.sim.bullet import drop_banners, quiet_c_banners
from grasping.sim.world import SimWorld

ABLATIONS = Path(sys.executable).with_name("ablations")
NOISE = {
    "pybullet's import banner": re.compile(r"pybullet build time"),
    "pybullet's connect banner": re.compile(r"argv\[0\]="),
    "an ANSI escape": re.compile("\x1b\\["),
    "a core_worker.cc line": re.compile(r"core_worker\.cc"),
    "Ray Data's progress-bar banner": re.compile(r"Progress bars disabled"),
    "Ray Data's execution banner": re.compile(r"execution finished|Starting execution of Dataset"),
}


class SceneBlocks:
    """A Ray Data worker that holds its own pybullet world, as the teacher's labelling workers hold a model."""

    def __init__(self, *, scale: str) -> None:
        self.world = SimWorld(SimConfig.preset(scale), seed=0)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        blocks = [self.world.reset_scene(int(i)) for i in batch["scene"]]
        return {"scene": batch["scene"], "blocks": np.asarray(blocks, dtype=np.int64)}


def scene_blocks(ctx: Any, n_scenes: int = 4) -> dict[str, Any]:
    """A study step: a world in the trial itself, then ``n_scenes`` scenes through Ray Data's worker pool."""
    SimWorld(SimConfig.preset("smoke"), seed=0).close()
    shards = ctx.workdir / "scenes"
    shards.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table({"scene": np.arange(n_scenes, dtype=np.int64)}), shards / "part-00000.parquet")
    batches = ctx.map_batches(
        SceneBlocks, dataset=shards, fn_kwargs={"scale": "smoke"}, columns=["scene"], rows_per_batch=2
    )
    return {
        "scenes": int(sum(len(b["scene"]) for b in batches)),
        "blocks": int(sum(b["blocks"].sum() for b in batches)),
    }


STUDY = """\
name: quiet_logs
scale: smoke
seeds: [0]
stages:
  scenes:
    step: tests.test_quiet_logs:scene_blocks
    params: {n_scenes: 4}
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 4, stride: 2}
    resources: {cpus: 1, actors: auto}
"""


def test_a_sweep_logged_to_a_file_holds_no_noise(tmp_path: Path, subprocess_env: dict[str, str]) -> None:
    study = tmp_path / "quiet_logs.yaml"
    study.write_text(STUDY)
    log = tmp_path / "sweep.log"
    env = {k: v for k, v in subprocess_env.items() if k not in ("RAY_COLOR_PREFIX", "RAY_ADDRESS")}
    with log.open("wb") as out:  # a file, not a terminal: what a CI job or `> log` keeps
        done = subprocess.run(
            [str(ABLATIONS), "sweep", str(study), "--runs-dir", str(tmp_path / "runs")],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            timeout=900,
            check=False,
        )
    text = log.read_text(errors="replace")
    assert done.returncode == 0, text
    assert "scenes[seed=0]" in text and "bank[seed=0]" in text  # both trials ran and said so
    found = {what: [line for line in text.splitlines() if pattern.search(line)] for what, pattern in NOISE.items()}
    assert not {what: lines for what, lines in found.items() if lines}, text


def test_a_world_prints_nothing_on_stdout_or_stderr(capfd: pytest.CaptureFixture[str]) -> None:
    capfd.readouterr()
    world = SimWorld(SimConfig.preset("smoke"), seed=0)
    world.reset_scene(0)
    world.close()
    out, err = capfd.readouterr()
    assert (out, err) == ("", "")


def test_importing_the_cell_prints_no_banner(subprocess_env: dict[str, str]) -> None:
    # A fresh interpreter: in this one pybullet is imported already and its banner long gone.
    code = "import grasping.sim; from grasping.sim.world import SimWorld; SimWorld(grasping.sim.SimConfig(), seed=0)"
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, env=subprocess_env, timeout=120, check=True
    )
    assert (done.stdout, done.stderr) == (b"", b"")


def test_what_else_is_printed_in_the_window_still_comes_out(capfd: pytest.CaptureFixture[str]) -> None:
    import ctypes

    capfd.readouterr()
    with quiet_c_banners():
        os.write(1, b"argv[0]=\nreal output\n")
        ctypes.CDLL(None).printf(b"a C-level error\n")  # buffered by C's stdio until the window closes
        os.write(2, b"pybullet build time: now\nb3Error: a real one\n")
    out, err = capfd.readouterr()
    assert out == "real output\na C-level error\n"
    assert err == "b3Error: a real one\n"
    assert drop_banners(b"x\n  argv[0]=\ny") == b"x\ny"

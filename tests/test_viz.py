"""Episode recordings: a sim episode and a real-cell-like one (no scene state) make valid .rrd files,
with the 0/1 outcome and the running success rate of each pick, and the recording's own description of
itself (model, episode, picks, successes) read back from the file."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ablations.rrdfile import recording_property

from grasping.episode import run_epoch
from grasping.geometry import Workspace
from grasping.recording_layout import EPISODE_PROPERTY
from grasping.sim import SimCell, SimConfig
from grasping.sim.labellers import HumanLikeOracle
from grasping.types import Grasp, Observation, PickOutcome
from grasping.viz import EpisodeRecorder, episode_identity, grasp_strips_px

RERUN = Path(sys.executable).parent / "rerun"  # the CLI installed with the rerun-sdk of this venv


def _rerun(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), "rrd", *args], capture_output=True, text=True, timeout=60, check=False)


def _verify(path: Path) -> str:
    done = _rerun("verify", str(path))
    assert done.returncode == 0, done.stdout + done.stderr
    printed = _rerun("print", str(path))
    assert printed.returncode == 0, printed.stderr
    return printed.stdout + printed.stderr


def _success_on_pick_timeline(path: Path, entity: str = "pick/success") -> dict[int, float]:
    """The ``entity`` scalar at each step of the ``pick`` timeline, read back from the file by rerun."""
    done = _rerun("print", "-vvv", str(path))
    assert done.returncode == 0, done.stderr
    values = {}
    for chunk in done.stdout.split("Chunk(")[1:]:
        if chunk.splitlines()[0].rstrip().endswith(f"/{entity} -"):
            for pick, value in re.findall(r"row_\w+\s*┆[^┆]+┆\s*(\d+)\s*┆\s*\[([-\d.]+)\]", chunk):
                values[int(pick)] = float(value)
    return values


def test_sim_episode_recording(tmp_path):
    path = tmp_path / "episodes" / "ep0.rrd"
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        oracle = HumanLikeOracle(cell, rng=np.random.default_rng(0), n_angles=16)
        with EpisodeRecorder(path, workspace=cell.workspace, name="sim-ep0") as rec:

            def log(obs, grasp, outcome):
                rec.log_pick(
                    index=outcome.info["pick_index"],
                    obs=obs,
                    grasp=grasp,
                    outcome=outcome,
                    affordance=obs.depth_m / max(float(obs.depth_m.max()), 1e-6),
                    scene=obs.info["scene"],
                )

            outcomes = run_epoch(cell, oracle, max_picks=4, on_pick=log)
        assert rec.picks == len(outcomes) == 4
    text = _verify(path)
    for entity in (
        "image/depth",
        "image/rgb",
        "image/rgb/grasp",
        "image/affordance",
        "world/blocks",
        "world/gripper",
        "pick/success",
    ):
        assert f"/{entity}" in text, entity
    assert _success_on_pick_timeline(path) == {o.info["pick_index"]: float(o.success) for o in outcomes}
    assert 0 < sum(o.success for o in outcomes) < 4  # both colours of grasp drawing are exercised
    running = [sum(o.success for o in outcomes[: i + 1]) / (i + 1) for i in range(len(outcomes))]
    rate = _success_on_pick_timeline(path, "pick/success_rate")
    assert [rate[o.info["pick_index"]] for o in outcomes] == pytest.approx(running)
    # no model or episode number in "sim-ep0": the file says only what it knows
    successes = sum(o.success for o in outcomes)
    assert recording_property(path, name=EPISODE_PROPERTY) == {"picks": 4, "successes": successes}


def test_real_cell_episode_without_scene_state(tmp_path):
    ws = Workspace(size_px=48)
    path = tmp_path / "real.rrd"
    rec = EpisodeRecorder(path, workspace=ws, name="teacher-epoch0003-s001")
    depth = np.zeros((48, 48), np.float32)
    depth[20:26, 20:30] = 0.03
    obs = Observation(depth_m=depth, workspace=ws)  # no RGB, no sim scene
    for i, ok in enumerate([False, True]):
        g = Grasp(row=23, col=25, angle_index=3, n_angles=16)
        rec.log_pick(index=i, obs=obs, grasp=g, outcome=PickOutcome(grasp=g, success=ok, pose=(0.0, 0.0, 0.01, 0.3)))
    rec.close()
    rec.close()  # closing twice is harmless
    with pytest.raises(RuntimeError, match="closed"):
        rec.log_pick(index=2, obs=obs, grasp=g, outcome=PickOutcome(grasp=g, success=True, pose=(0, 0, 0, 0)))
    text = _verify(path)
    assert "/image/depth" in text and "/world/blocks" not in text
    assert _success_on_pick_timeline(path) == {0: 0.0, 1: 1.0}
    assert _success_on_pick_timeline(path, "pick/success_rate") == {0: 0.0, 1: 0.5}
    said = recording_property(path, name=EPISODE_PROPERTY)
    assert said == {"model": "teacher", "episode": 3, "picks": 2, "successes": 1}  # as the real cell names it


def test_a_recording_says_which_model_and_episode_it_is():
    assert episode_identity("teacher episode 3") == ("teacher", 3)  # the simulated evaluation's names
    assert episode_identity("student:label_fraction:0.1 episode 12") == ("student:label_fraction:0.1", 12)
    assert episode_identity("student-epoch0007-s002") == ("student", 7)  # the real cell's
    assert episode_identity("sim-ep0") == (None, None)


def test_given_identity_wins_over_the_name(tmp_path):
    ws = Workspace(size_px=48)
    obs = Observation(depth_m=np.zeros((48, 48), np.float32), workspace=ws)
    g = Grasp(row=23, col=25, angle_index=3, n_angles=16)
    with EpisodeRecorder(tmp_path / "x.rrd", workspace=ws, name="teacher episode 3", model="proxy", episode=9) as rec:
        rec.log_pick(index=0, obs=obs, grasp=g, outcome=PickOutcome(grasp=g, success=True, pose=(0, 0, 0, 0)))
    assert recording_property(tmp_path / "x.rrd", name=EPISODE_PROPERTY) == {
        "model": "proxy",
        "episode": 9,
        "picks": 1,
        "successes": 1,
    }
    with pytest.raises(ValueError, match="not a readable rerun recording"):
        (tmp_path / "notes.rrd").write_text("not a recording")
        recording_property(tmp_path / "notes.rrd", name=EPISODE_PROPERTY)


def test_grasp_drawing_geometry():
    ws = Workspace(size_px=338)
    strips = grasp_strips_px(Grasp(row=100, col=200, angle_index=0, n_angles=16), ws)
    stroke = strips[0]
    # at angle 0 the fingers close along the column axis (x on screen), 85 mm apart
    assert stroke[0][1] == pytest.approx(100.5) and stroke[1][1] == pytest.approx(100.5)
    assert stroke[1][0] - stroke[0][0] == pytest.approx(0.085 / ws.res_m_per_px)

"""Episode recordings: a sim episode and a real-cell-like one (no scene state) make valid .rrd files."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from grasping.episode import run_epoch
from grasping.geometry import Workspace
from grasping.sim import SimCell, SimConfig
from grasping.sim.labellers import HumanLikeOracle
from grasping.types import Grasp, Observation, PickOutcome
from grasping.viz import EpisodeRecorder, grasp_strips_px

RERUN = Path(sys.executable).parent / "rerun"  # the CLI installed with the rerun-sdk of this venv


def _verify(path: Path) -> str:
    done = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    printed = subprocess.run([str(RERUN), "rrd", "print", str(path)], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    return printed.stdout + printed.stderr


def _success_on_pick_timeline(path: Path) -> dict[int, float]:
    """The ``pick/success`` scalar at each step of the ``pick`` timeline, read back from the file by rerun."""
    done = subprocess.run([str(RERUN), "rrd", "print", "-vvv", str(path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    values = {}
    for chunk in done.stdout.split("Chunk(")[1:]:
        if chunk.splitlines()[0].rstrip().endswith("/pick/success -"):
            for pick, value in re.findall(r"row_\w+\s*┆[^┆]+┆\s*(\d+)\s*┆\s*\[([-\d.]+)\]", chunk):
                values[int(pick)] = float(value)
    return values


def test_sim_episode_recording(tmp_path):
    path = tmp_path / "episodes" / "ep0.rrd"
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        oracle = HumanLikeOracle(cell, rng=np.random.default_rng(0), n_angles=16)
        with EpisodeRecorder(path, workspace=cell.workspace, name="sim-ep0") as rec:
            def log(obs, grasp, outcome):
                rec.log_pick(index=outcome.info["pick_index"], obs=obs, grasp=grasp, outcome=outcome,
                             affordance=obs.depth_m / max(float(obs.depth_m.max()), 1e-6),
                             scene=obs.info["scene"])

            outcomes = run_epoch(cell, oracle, max_picks=4, on_pick=log)
        assert rec.picks == len(outcomes) == 4
    text = _verify(path)
    for entity in ("image/depth", "image/rgb", "image/rgb/grasp", "image/affordance", "world/blocks",
                   "world/gripper", "pick/success"):
        assert f"/{entity}" in text, entity
    assert _success_on_pick_timeline(path) == {o.info["pick_index"]: float(o.success) for o in outcomes}
    assert 0 < sum(o.success for o in outcomes) < 4  # both colours of grasp drawing are exercised


def test_real_cell_episode_without_scene_state(tmp_path):
    ws = Workspace(size_px=48)
    path = tmp_path / "real.rrd"
    rec = EpisodeRecorder(path, workspace=ws, name="real-ep")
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


def test_grasp_drawing_geometry():
    ws = Workspace(size_px=338)
    strips = grasp_strips_px(Grasp(row=100, col=200, angle_index=0, n_angles=16), ws)
    stroke = strips[0]
    # at angle 0 the fingers close along the column axis (x on screen), 85 mm apart
    assert stroke[0][1] == pytest.approx(100.5) and stroke[1][1] == pytest.approx(100.5)
    assert stroke[1][0] - stroke[0][0] == pytest.approx(0.085 / ws.res_m_per_px)

"""The episode blueprint: a real pybullet episode recording, laid out by it, verifies with
``rerun rrd verify`` and carries the five views over the recording's entities; the ``.rbl`` for the
replay path verifies too; a failed merge leaves the recording as it was."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dashboards.blueprint import APPLICATION_ID, VIEW_NAMES, embed_blueprint, replay_files, save_blueprint
from grasping.episode import run_epoch
from grasping.sim import SimCell, SimConfig
from grasping.sim.labellers import HumanLikeOracle
from grasping.viz import EpisodeRecorder

RERUN = Path(sys.executable).with_name("rerun")


def _rerun(*args: str) -> str:
    done = subprocess.run([str(RERUN), "rrd", *args], capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout + done.stderr


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    """Three picks of the human-like oracle in the smoke cell, recorded as the evaluation records them."""
    path = tmp_path_factory.mktemp("episode") / "episodes" / "teacher-epoch000.rrd"
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        oracle = HumanLikeOracle(cell, rng=np.random.default_rng(0), n_angles=16)
        with EpisodeRecorder(path, workspace=cell.workspace, name="teacher epoch 0") as rec:
            def log(obs, grasp, outcome) -> None:  # noqa: ANN001
                rec.log_pick(index=outcome.info["pick_index"], obs=obs, grasp=grasp, outcome=outcome,
                             affordance=obs.depth_m / max(float(obs.depth_m.max()), 1e-6), scene=obs.info["scene"])

            run_epoch(cell, oracle, max_picks=3, on_pick=log)
    return path


def test_a_recording_with_the_blueprint_verifies_and_holds_the_layout(episode, tmp_path):
    laid_out = embed_blueprint(episode, out=tmp_path / "laid-out.rrd")
    assert laid_out.stat().st_size > episode.stat().st_size
    _rerun("verify", str(laid_out))
    text = _rerun("print", "-vvv", str(laid_out))
    for name in VIEW_NAMES:
        assert f"[{name}]" in text, name  # each view's display name
    for origin in ("[image]", "[world]", "[pick/success]"):
        assert origin in text, origin
    # the recording itself is all there, under the application id the blueprint was made for
    for entity in ("/image/depth", "/image/rgb", "/image/affordance", "/world/blocks", "/world/gripper", "/pick/success"):
        assert entity in text, entity
    assert text.count(f'"{APPLICATION_ID}"') >= 2  # the blueprint store and the recording store
    assert not list(tmp_path.glob(".*")), "no temporary files are left behind"


def test_in_place_embedding_keeps_a_valid_file(episode, tmp_path):
    copy = tmp_path / "copy.rrd"
    copy.write_bytes(episode.read_bytes())
    assert embed_blueprint(copy) == copy
    _rerun("verify", str(copy))
    assert "[heightmap]" in _rerun("print", "-vvv", str(copy))


def test_replay_files_give_the_viewer_a_valid_layout_next_to_the_recording(episode):
    files = replay_files(episode)
    assert files[0] == episode and files[1].suffix == ".rbl" and files[1].parent == episode.parent
    _rerun("verify", str(files[1]))
    assert "[success over time]" in _rerun("print", "-vvv", str(files[1]))


def test_bad_input_is_refused_and_nothing_is_lost(tmp_path):
    with pytest.raises(ValueError, match=r"must end in \.rbl"):
        save_blueprint(tmp_path / "layout.rrd")
    not_a_recording = tmp_path / "notes.rrd"
    not_a_recording.write_text("not a recording")
    with pytest.raises(ValueError, match="rerun rrd merge of .*notes.rrd failed"):
        embed_blueprint(not_a_recording)
    assert not_a_recording.read_text() == "not a recording"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.rrd"]

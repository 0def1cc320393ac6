"""The episode layout travels inside the recording: a real pybullet episode, recorded as the evaluation
records it, verifies with ``rerun rrd verify``, holds its blueprint (the five views, for the recording's
application id), and every entity the layout names is one the recording logs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader, StoreEntry

from grasping.episode import run_epoch
from grasping.recording_layout import APPLICATION_ID, VIEW_NAMES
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

            def log(obs, grasp, outcome) -> None:
                rec.log_pick(
                    index=outcome.info["pick_index"],
                    obs=obs,
                    grasp=grasp,
                    outcome=outcome,
                    affordance=obs.depth_m / max(float(obs.depth_m.max()), 1e-6),
                    scene=obs.info["scene"],
                )

            run_epoch(cell, oracle, max_picks=3, on_pick=log)
    return path


def _rows(reader: RrdReader, store: StoreEntry) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for chunk in reader.stream(store=store):
        for row in chunk.to_record_batch().to_pylist():
            out.setdefault(chunk.entity_path, {}).update(row)
    return out


def test_the_recording_holds_its_layout_and_verifies(episode):
    _rerun("verify", str(episode))
    reader = RrdReader(episode)
    (recording,), (blueprint,) = reader.recordings(), reader.blueprints()
    # the viewer applies a blueprint to recordings of its application id
    assert recording.application_id == blueprint.application_id == APPLICATION_ID
    text = _rerun("print", "-vvv", str(episode))
    for name in VIEW_NAMES:
        assert f"[{name}]" in text, name  # each view's display name
    for origin in ("[image]", "[world]", "[pick]"):
        assert origin in text, origin


def test_every_entity_the_layout_names_is_recorded(episode):
    reader = RrdReader(episode)
    logged = set(_rows(reader, reader.recordings()[0]))
    layout = _rows(reader, reader.blueprints()[0])
    views = {path: row for path, row in layout.items() if path.startswith("/view/") and path.count("/") == 2}
    assert sorted(row["ViewBlueprint:display_name"][0] for row in views.values()) == sorted(VIEW_NAMES)
    for path, row in views.items():
        origin = "/" + row["ViewBlueprint:space_origin"][0].strip("/")
        assert any(e == origin or e.startswith(origin + "/") for e in logged), (origin, sorted(logged))
        for query in layout[f"{path}/ViewContents"]["ViewContents:query"]:
            if not query.startswith("$origin") and not query.endswith("/**"):
                assert "/" + query.strip("/") in logged, (query, sorted(logged))
    assert {"/pick/success", "/pick/success_rate"} <= logged

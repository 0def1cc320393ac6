"""``ablations replay`` on a simulated evaluation's real recordings, logged to the real MLflow server as
the evaluation step logs them: listed with what each recording says of itself, in the order the run
names its models (teacher before student, not alphabetical), and a teacher and a student episode merged
side by side on one timeline, each laid out with the layout its own file carries."""

from __future__ import annotations

import re
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from ablations.cli import main
from ablations.track import log_params
from mlflow import MlflowClient
from rerun.chunk import RrdReader

from grasping.recording_layout import VIEW_NAMES
from grasping.sim_eval import run_episodes
from tests.eval_rigs import smoke_setup

RERUN = Path(sys.executable).with_name("rerun")


@pytest.fixture(scope="module")
def evaluated(mlflow_server: str, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One recorded episode per model of two untrained models in the smoke cell, in an MLflow run."""
    tmp = tmp_path_factory.mktemp("evaluated")
    _, recordings, jobs = run_episodes(setup=smoke_setup(tmp), picks=4, record_episodes=1)
    client = MlflowClient(tracking_uri=mlflow_server)
    run_id = client.create_run(client.create_experiment(f"replay-{uuid.uuid4().hex[:8]}")).info.run_id
    log_params(client, run_id, {"models": ["teacher", "student"], "picks": 4})  # as the step's params are logged
    for (name, episode), blob in sorted(recordings.items()):  # as evaluate_in_sim logs them (student first)
        path = tmp / "episodes" / f"{name}-episode{episode:03d}.rrd"
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(blob)
        client.log_artifact(run_id, str(path), "episodes")
    recorded = {(r.records[0].model, r.records[0].unit): r.records for r in jobs if r.recording is not None}
    return {"uri": mlflow_server, "run_id": run_id, "recorded": recorded}


def _replay(evaluated: dict, tmp_path: Path, *args: str) -> list[str]:
    return ["replay", evaluated["run_id"], *args, "--tracking-uri", evaluated["uri"], "--runs-dir", str(tmp_path)]


def test_list_shows_each_episode_in_the_order_the_run_names_its_models(evaluated, tmp_path, capsys):
    assert main(_replay(evaluated, tmp_path, "--list")) == 0
    header, *lines = capsys.readouterr().out.strip().splitlines()
    assert header.split() == ["#", "model", "episode", "picks", "successes", "file"]
    rows = [line.split() for line in lines]
    assert [r[1] for r in rows] == ["teacher", "student"]
    for _index, model, episode, picks, successes, file in rows:
        records = evaluated["recorded"][(model, int(episode))]
        assert (int(picks), int(successes)) == (len(records), sum(r.success for r in records))
        assert file == f"{model}-episode{int(episode):03d}.rrd"
    # --episode counts in the same order: the default is the teacher's, 1 the student's
    assert main(_replay(evaluated, tmp_path, "--print-path")) == 0
    assert Path(capsys.readouterr().out.strip()).name == "teacher-episode000.rrd"
    assert main(_replay(evaluated, tmp_path, "--episode", "1", "--print-path")) == 0
    assert Path(capsys.readouterr().out.strip()).name == "student-episode000.rrd"


def _entities(path: Path) -> dict[str, int]:
    reader = RrdReader(path)
    rows: dict[str, int] = {}
    for chunk in reader.stream(store=reader.recordings()[0]):
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_compare_sets_teacher_and_student_side_by_side_on_one_timeline(evaluated, tmp_path, capsys):
    assert main(_replay(evaluated, tmp_path, "--compare", "--print-path")) == 0
    merged = Path(capsys.readouterr().out.strip())
    assert merged.parent == tmp_path / "cache" / evaluated["run_id"] / "compare"
    done = subprocess.run(
        [str(RERUN), "rrd", "verify", str(merged)], capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 0, done.stderr
    entities = _entities(merged)
    cache = tmp_path / "cache" / evaluated["run_id"] / "episodes"
    sides = {"/teacher_episode_0": "teacher-episode000.rrd", "/student_episode_0": "student-episode000.rrd"}
    for side, source in sides.items():
        # every row of each episode, under its side's prefix, on the shared pick timeline
        own = {e: n for e, n in _entities(cache / source).items() if not e.startswith("/__properties")}
        assert {e: entities.get(side + e) for e in own} == own, side
    reader = RrdReader(merged)
    (blueprint,) = reader.blueprints()
    names, origins = set(), set()
    for chunk in reader.stream(store=blueprint):
        for row in chunk.to_record_batch().to_pylist():
            names.update(row.get("ViewBlueprint:display_name") or [])
            origins.update(row.get("ViewBlueprint:space_origin") or [])
    assert names == {f"{m} episode 0: {v}" for m in ("teacher", "student") for v in VIEW_NAMES}
    assert {"/teacher_episode_0/image", "/student_episode_0/pick", "/student_episode_0/world"} <= origins


def test_compare_named_rows_and_bad_input(evaluated, tmp_path, capsys):
    assert main(_replay(evaluated, tmp_path, "--compare", "1", "0", "--no-open")) == 0
    assert Path(capsys.readouterr().out.strip()).name == "student-episode000--teacher-episode000.rrd"
    assert main(_replay(evaluated, tmp_path, "--compare", "0")) == 2
    assert "name two or more episodes" in capsys.readouterr().err
    assert main(_replay(evaluated, tmp_path, "--compare", "0", "5")) == 2
    assert re.search(r"--compare 5: run \w+ has 2 episodes \(0\.\.1\)", capsys.readouterr().err)
    assert main(_replay(evaluated, tmp_path, "--list", "--episode", "1")) == 2  # one of them, not both
    assert main(["replay", "0" * 32, "--list", "--tracking-uri", evaluated["uri"], "--runs-dir", str(tmp_path)]) == 2
    assert "no run" in capsys.readouterr().err
    assert not list((tmp_path / "cache").rglob(".partial*")), "nothing half-written is left in the cache"


def _plain_recording(path: Path, *, x: float) -> Path:
    """A recording with no layout and no properties, as older files and other steps' files are."""
    import rerun as rr

    rec = rr.RecordingStream("toy-replay")
    rec.save(str(path))
    for step in range(3):
        rec.set_time("step", sequence=step)
        rec.log("points", rr.Points3D([[x, 0.0, float(step)]]))
    rec.flush()
    rec.disconnect()
    return path


def test_recordings_without_a_layout_merge_under_the_viewers_own_layout(tmp_path):
    from ablations.rrdfile import side_by_side

    a, b = _plain_recording(tmp_path / "a.rrd", x=0.0), _plain_recording(tmp_path / "b.rrd", x=1.0)
    merged = side_by_side([("left run", a), ("right:run", b)], out=tmp_path / "out" / "ab.rrd")
    done = subprocess.run(
        [str(RERUN), "rrd", "verify", str(merged)], capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 0, done.stderr
    assert {e: n for e, n in _entities(merged).items() if "points" in e} == {
        "/left_run/points": 3,
        "/right_run/points": 3,
    }
    (blueprint,) = RrdReader(merged).blueprints()
    viewport = [
        row
        for c in RrdReader(merged).stream(store=blueprint)
        if c.entity_path == "/viewport"
        for row in c.to_record_batch().to_pylist()
    ]
    assert viewport[-1]["ViewportBlueprint:auto_views"] == [True]
    with pytest.raises(ValueError, match="comparing needs two or more"):
        side_by_side([("a", a)], out=tmp_path / "one.rrd")
    with pytest.raises(ValueError, match="must differ"):
        side_by_side([("a b", a), ("a:b", b)], out=tmp_path / "same.rrd")
    assert sorted(p.name for p in tmp_path.rglob("*.rrd")) == ["a.rrd", "ab.rrd", "b.rrd"]

"""The batching inference service, with the service on CPU: the same grasps as local inference."""

from __future__ import annotations

import dataclasses
import functools
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from ablations.pool import PoolConfig, run_pool
from ablations.serve import serve

from grasping.evaluation import _load_bytes
from grasping.inference import BatchScorer
from grasping.policy import GraspPolicy
from grasping.sim import SimCell
from grasping.sim_eval import run_episodes
from grasping.types import Observation
from tests.eval_rigs import smoke_setup


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return smoke_setup(tmp_path_factory.mktemp("models"))


def _scenes(setup, n):
    with SimCell(setup.sim, seed=3) as cell:
        out = []
        for i in range(n):
            cell.reset_scene(i)
            out.append(cell.observe())
        return out


def test_batched_scoring_equals_the_local_policy(setup):
    scenes = _scenes(setup, 5)
    scorer = BatchScorer(models=setup.models, workspace=setup.sim.workspace, device="cpu")
    requests = [(name, obs.depth_m) for obs in scenes for name in ("teacher", "student")]
    batched = scorer(requests)
    for (name, depth), grasp in zip(requests, batched):
        local = GraspPolicy(_load_bytes(setup.models[name]), workspace=setup.sim.workspace)(
            Observation(depth_m=depth, workspace=setup.sim.workspace)
        )
        assert (grasp.row, grasp.col, grasp.angle_index) == (local.row, local.col, local.angle_index)
        assert grasp.score == pytest.approx(local.score, rel=1e-4)
    with pytest.raises(ValueError, match="no model 'nope'"):
        scorer([("nope", scenes[0].depth_m)])


def test_the_service_batches_concurrent_callers(setup, ray_session):
    scenes = _scenes(setup, 4)
    factory = functools.partial(BatchScorer, models=setup.models, workspace=setup.sim.workspace, device="cpu")
    local = factory()([("teacher", obs.depth_m) for obs in scenes])
    with serve(factory, max_wait_ms=200) as served:
        with ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(lambda obs: served([("teacher", obs.depth_m)])[0], scenes * 2))
        sizes = served.batch_sizes()
    assert [(g.row, g.col, g.angle_index) for g in answers] == [(g.row, g.col, g.angle_index) for g in local * 2]
    assert sum(sizes) == 8 and max(sizes) > 1  # requests of several callers answered by one call


def test_episodes_on_actors_with_served_inference_pick_as_local_inference(setup, ray_session):
    local, _, _ = run_episodes(setup=setup, picks=16)
    factory = functools.partial(BatchScorer, models=setup.models, workspace=setup.sim.workspace, device="cpu")

    def pool_map(fn, items, num_workers=None):  # noqa: ANN001, ANN202
        return run_pool(fn, list(items), config=PoolConfig(num_workers=2)).ordered()

    with serve(factory) as served:
        remote = dataclasses.replace(setup, served=served, models={name: b"" for name in setup.models})
        sharded, _, _ = run_episodes(setup=remote, picks=16, map_fn=pool_map)
    for name in local:
        assert [(r.unit, r.row, r.col, r.angle_index, r.success) for r in sharded[name]] == [
            (r.unit, r.row, r.col, r.angle_index, r.success) for r in local[name]
        ]
        assert np.allclose([r.score for r in sharded[name]], [r.score for r in local[name]], rtol=1e-4)

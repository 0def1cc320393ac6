"""Sharded simulated evaluation on real Ray actors: the same picks on any number of actors, a killed
actor's episode redone and counted once, bank states paired across models."""

from __future__ import annotations

import pytest
from ablations.pool import PoolConfig, run_pool

from grasping.sim.bank import collect_episode, number_states
from grasping.sim_eval import paired_summary, run_bank, run_episodes
from tests.eval_rigs import DiesOnceWorker, smoke_setup

PICKS = 24


def _pool_map(actors: int, stats: list):
    def map_fn(fn, items, num_workers=None):  # noqa: ANN001, ANN202 - the ctx.map contract
        out = run_pool(fn, list(items), config=PoolConfig(num_workers=actors))
        stats.append(out.stats)
        return out.ordered()

    return map_fn


def _key(rows):
    return [(r.model, r.unit, r.pick, r.row, r.col, r.angle_index, r.success, round(r.score, 6)) for r in rows]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return smoke_setup(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def serial(setup):
    by_model, recordings, _ = run_episodes(setup=setup, picks=PICKS, record_episodes=1)
    return by_model, recordings


def test_episodes_give_the_same_picks_in_process_and_on_one_or_two_actors(setup, serial, ray_session):
    by_model, recordings = serial
    assert {m: len(rows) for m, rows in by_model.items()} == {"teacher": PICKS, "student": PICKS}
    assert {m for m, _ in recordings} == {"teacher", "student"} and all(recordings.values())
    for actors in (1, 2):
        stats: list = []
        sharded, _, jobs = run_episodes(setup=setup, picks=PICKS, map_fn=_pool_map(actors, stats))
        for model in by_model:
            assert _key(sharded[model]) == _key(by_model[model]), (actors, model)
        # really that many actor processes at once (each wave of episodes starts its own)
        assert max(s.workers for s in stats) == actors and len({j.pid for j in jobs}) >= actors
        assert all(s.duplicates_dropped == 0 and s.restarts == 0 for s in stats)
    # every model starts on the same scenes: episode 0 is the same bin for both
    assert by_model["teacher"][0].unit == by_model["student"][0].unit == 0


def test_a_killed_actors_episode_is_redone_from_its_start_and_counted_once(setup, serial, ray_session, tmp_path):
    by_model, _ = serial
    stats: list = []
    worker = DiesOnceWorker(setup, log_dir=str(tmp_path), victim=1, model="teacher")
    sharded, _, _ = run_episodes(setup=setup, picks=PICKS, map_fn=_pool_map(2, stats), worker=worker)
    assert (tmp_path / "killed").exists()
    for model in by_model:
        assert _key(sharded[model]) == _key(by_model[model]), model
    assert sum(s.restarts for s in stats) == 1 and sum(s.requeued for s in stats) == 1
    assert sum(s.duplicates_dropped for s in stats) == 0
    attempts = [line.split() for line in (tmp_path / "attempts.txt").read_text().splitlines()]
    victim = [pid for model, episode, pid in attempts if model == "teacher" and episode == "1"]
    assert len(victim) == 2 and victim[0] != victim[1]  # redone in another process
    assert int((tmp_path / "killed").read_text()) == int(victim[0])


def test_bank_states_pair_across_models_and_actors(setup, ray_session):
    states = number_states([collect_episode(config=setup.sim, seed=4, episode=e, stride=2) for e in range(2)], 10)
    serial, _ = run_bank(setup=setup, states=states, shard=3)
    stats: list = []
    sharded, jobs = run_bank(setup=setup, states=states, map_fn=_pool_map(2, stats), shard=3)
    for model in serial:
        assert [r.unit for r in serial[model]] == list(range(10))
        assert _key(sharded[model]) == _key(serial[model])
        assert [r.cluster for r in serial[model]] == [s.episode for s in states]
    out = paired_summary(serial["student"], serial["teacher"])
    assert out["n"] == 10 and out["both"] + out["only_first"] + out["only_second"] + out["neither"] == 10
    with pytest.raises(ValueError, match="no states"):
        run_bank(setup=setup, states=[])

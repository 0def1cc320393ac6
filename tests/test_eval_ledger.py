"""An interrupted episodic evaluation resumes from its ledger of finished jobs with the same picks, in
``run_episodes`` and in the evaluation step (a restarted trial runs none of its finished jobs again)."""

from __future__ import annotations

import pytest

from grasping import studies
from grasping.eval_ledger import JobLedger
from grasping.sim_eval import run_episodes
from tests.eval_rigs import model_bytes, smoke_setup
from tests.inline_ctx import InlineContext, InlineUpstream

PICKS = 24


class Interrupted(Exception):
    pass


def _key(by_model):
    return {
        m: [(r.unit, r.pick, r.row, r.col, r.angle_index, r.success, round(r.score, 6)) for r in rows]
        for m, rows in by_model.items()
    }


def test_an_interrupted_episodic_evaluation_resumes_where_it_stopped_with_the_same_picks(tmp_path):
    setup = smoke_setup(tmp_path / "models")
    whole, whole_recordings, _ = run_episodes(setup=setup, picks=PICKS, record_episodes=1)
    ledger = JobLedger(tmp_path / "ledger")
    finished = []

    def dies_after_three(fn, items, **_):  # noqa: ANN001, ANN202 - the ctx.map contract, on_done as the step wires it
        out = []
        for job in items:
            if len(finished) == 3:
                raise Interrupted
            result = fn(job)
            ledger.append(job, result)
            finished.append((job.model, job.episode))
            out.append(result)
        return out

    with pytest.raises(Interrupted):
        run_episodes(setup=setup, picks=PICKS, map_fn=dies_after_three, record_episodes=1)
    kept = ledger.load()
    assert sorted(kept) == sorted(finished) and len(kept) == 3

    rerun = []

    def counts(fn, items, **_):  # noqa: ANN001, ANN202
        rerun.extend((job.model, job.episode) for job in items)
        return [fn(job) for job in items]

    resumed, recordings, jobs = run_episodes(setup=setup, picks=PICKS, map_fn=counts, record_episodes=1, completed=kept)
    assert _key(resumed) == _key(whole)  # the uninterrupted run's picks, pick for pick
    assert sorted(recordings) == sorted(whole_recordings)
    assert rerun and not set(rerun) & set(kept)  # finished jobs are not run again
    assert len(jobs) == len(rerun) + len(kept)
    for key, result in kept.items():  # recordings and costs come back whole
        assert result.records and result.cpu_s > 0
        if key in whole_recordings:
            assert result.recording is not None and result.recording[:4] == whole_recordings[key][:4]


def test_a_job_file_that_is_not_whole_is_run_again(tmp_path):
    setup = smoke_setup(tmp_path / "models")
    ledger = JobLedger(tmp_path / "ledger")
    run_episodes(
        setup=setup,
        picks=4,
        map_fn=lambda fn, items, **_: [ledger.append(j, r) or r for j, r in ((j, fn(j)) for j in items)],
    )
    files = sorted((tmp_path / "ledger").glob("episode-*.json"))
    assert files and len(ledger.load()) == len(files)
    files[0].write_text(files[0].read_text()[:-20])  # cut short, as a crash mid-write would without the rename
    (tmp_path / "ledger" / "episode-000009-0000000000000000.json").write_text('{"model": "x"}')
    assert len(ledger.load()) == len(files) - 1


def test_the_evaluation_step_keeps_its_jobs_and_a_restarted_trial_runs_none_again(tmp_path):
    root = tmp_path / "teacher"
    (root / "model").mkdir(parents=True)
    (root / "model" / "model.pt").write_bytes(model_bytes(tmp_path, seed=0, name="teacher"))
    up = InlineUpstream(stage="teacher", params={}, result={}, artifact_root=root, name="teacher")

    class Counting(InlineContext):
        def map(self, fn, items, **kwargs):  # noqa: ANN001, ANN003, ANN201
            items = list(items)
            self.ran = getattr(self, "ran", 0) + len(items)
            return super().map(fn, items, **kwargs)

    first = Counting(tmp_path / "ctx", upstreams={"teacher": up})
    out = studies.evaluate_in_sim(first, mode="episodes", picks=6, models=("teacher",), record_episodes=1)
    assert first.ran > 0 and list((first.checkpoint_dir / "episode_jobs").glob("episode-*.json"))
    # the same trial restarted (same checkpoint folder): every job comes from the ledger
    again = Counting(tmp_path / "ctx", upstreams={"teacher": up})
    out2 = studies.evaluate_in_sim(again, mode="episodes", picks=6, models=("teacher",), record_episodes=1)
    assert getattr(again, "ran", 0) == 0
    assert out2["teacher_success_rate"] == out["teacher_success_rate"] and out2["teacher_attempts"] == 6
    assert again.progress[0] == (6, 6, "picks")
    assert len(again.episodes) == len(first.episodes) == 1

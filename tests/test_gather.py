"""``gather``: one trial fed by every trial of an upstream stage (an evaluation of every grid point)."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
from ablations.plan import build_plan
from ablations.spec import SpecError, load_study
from ablations.sweep import run_sweep
from rich.console import Console

STUDY = """\
name: {name}
seeds: [0, 1]
stages:
  data:
    step: tests.toy_steps:make_data
    params: {{n: 3, salt: {salt}}}
  train:
    step: tests.toy_steps:train
    needs: [data]
    grid: {{lr: [0.1, 1.0, 10.0]}}
  all_of_them:
    step: tests.toy_steps:gathered_losses
    gather: [train]
    params: {{salt: {salt}}}
"""


def _study(tmp_path: Path, text: str = STUDY) -> Path:
    salt = uuid.uuid4().hex[:8]
    path = tmp_path / "gather.yaml"
    path.write_text(text.format(name=f"toy-gather-{salt}", salt=salt))
    return path


def test_a_gathering_stage_gets_one_trial_per_seed_fed_by_every_trial_of_that_seed(tmp_path):
    plan = build_plan(load_study(_study(tmp_path)))
    gathering = plan.of_stage("all_of_them")
    assert len(gathering) == 2  # one per seed, not one per grid point
    for trial in gathering:
        trains = [t for t in plan.of_stage("train") if t.seed == trial.seed]
        assert trial.upstream == {t.name: t.key for t in trains}
        for t in trains:  # forcing or failing any of them reaches the gathering trial
            assert trial in plan.dependants(t.key)
    assert gathering[0].key != gathering[1].key


def test_gather_runs_and_the_step_reads_every_trial(tmp_path, mlflow_server, ray_session):
    out = run_sweep(
        load_study(_study(tmp_path)),
        tracking_uri=mlflow_server,
        runs_root=tmp_path / "runs",
        console=Console(width=160),
    )
    assert out.exit_code == 0, [r.error for r in out.failed]
    trains = {r.name: r.result["loss"] for r in out.records if r.stage == "train"}
    for rec in (r for r in out.records if r.stage == "all_of_them"):
        seed = rec.labels["seed"]
        got = rec.result["losses"]
        assert sorted(got) == sorted(n for n in trains if n.endswith(f"seed={seed}]"))
        assert {name: loss for name, (_, loss) in got.items()} == {n: trains[n] for n in got}


@pytest.mark.parametrize(
    ("old", "new", "words"),
    [
        ("gather: [train]", "gather: [trian]", "stages.all_of_them.gather[0]: unknown stage 'trian'"),
        ("gather: [train]", "needs: [train]\n    gather: [train]", "'train' is in needs too"),
        ("gather: [train]", "gather: [train, train]", "a stage is listed twice"),
    ],
)
def test_bad_gather_is_refused(tmp_path, old, new, words):
    with pytest.raises(SpecError, match=words.replace("[", r"\[").replace("]", r"\]")):
        load_study(_study(tmp_path, STUDY.replace(old, new)))

"""Evaluation stages: models gathered from every grid point; bad stages refused when the study file loads
(exit 2 before anything runs); a bank from another cell, or a corrupt one, refused by the step naming the
file and what is wrong."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from ablations.spec import SpecError, load_study

from grasping import studies
from grasping.sim import SimConfig
from grasping.sim.bank import collect_episode, number_states, write_bank
from tests.eval_rigs import model_bytes
from tests.inline_ctx import InlineContext, InlineUpstream

ABLATIONS = Path(sys.executable).with_name("ablations")

STUDY = """\
name: eval-bad
scale: smoke
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {n_human: 10, n_robot: 10}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    params: {label_fraction: 1.0}
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 20}
  evaluate:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, proxy, bank]
    params: {mode: bank, models: [teacher]}
"""

BAD = [
    (
        "a model stage that holds no model",
        "models: [teacher]",
        "models: [teacher, bank]",
        "stages.evaluate.params.models[1]",
        ["stage 'bank' runs grasping.studies:bank_states, which holds no model"],
    ),
    (
        "a model stage not needed",
        "models: [teacher]",
        "models: [student]",
        "stages.evaluate.params.models[0]",
        ["model 'student' is not a stage this one needs"],
    ),
    (
        "an unknown mode",
        "mode: bank",
        "mode: paired",
        "stages.evaluate.params.mode",
        ["'paired' is not a mode; allowed: episodes, bank"],
    ),
    ("zero picks", "mode: bank,", "mode: bank, picks: 0,", "stages.evaluate.params.picks", ["must be an integer >= 1"]),
    (
        "episodes without picks",
        "mode: bank",
        "mode: episodes",
        "stages.evaluate.params.picks",
        ["episodes mode needs picks"],
    ),
    ("an empty bank", "n_states: 20", "n_states: 0", "stages.bank.params.n_states", ["n_states: int >= 1"]),
    (
        "bank mode without a bank",
        "needs: [teacher, proxy, bank]",
        "needs: [teacher, proxy]",
        "stages.evaluate.params.bank",
        ["bank mode reads the bank of stage 'bank'"],
    ),
    (
        "an unknown judging protocol",
        "models: [teacher]",
        "models: [teacher], proxy_protocols: [human, paper]",
        "stages.evaluate.params.proxy_protocols",
        ["'paper' is not one; allowed: human, teacher"],
    ),
    (
        "an unknown statistic",
        "models: [teacher]",
        "models: [teacher], proxy_statistics: [best]",
        "stages.evaluate.params.proxy_statistics",
        ["'best' is not one; allowed: last, ema"],
    ),
    (
        "negative actors",
        "params: {n_states: 20}",
        "params: {n_states: 20}\n    resources: {actors: -1}",
        "stages.bank.resources.actors",
        ["must be an integer >= 0 or 'auto'"],
    ),
]


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def test_the_good_study_loads(tmp_path):
    study = load_study(_write(tmp_path, STUDY))
    assert study.stages["evaluate"].params["mode"] == "bank"


@pytest.mark.parametrize(("old", "new", "field", "words"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_evaluation_stage_names_the_field(tmp_path, old, new, field, words):
    assert old in STUDY
    path = _write(tmp_path, STUDY.replace(old, new, 1))
    with pytest.raises(SpecError) as info:
        load_study(path)
    message = str(info.value)
    assert f"{path}:" in message and f": {field}: " in message, message
    for word in words:
        assert word in message, message


def test_more_actors_than_the_cluster_has_exits_2_before_anything_runs(tmp_path, mlflow_server, subprocess_env):
    """A fresh CLI process (its own local Ray of this machine's CPUs), as a user runs it."""
    path = _write(
        tmp_path, STUDY.replace("params: {n_states: 20}", "params: {n_states: 20}\n    resources: {actors: 512}")
    )
    out = subprocess.run(
        [str(ABLATIONS), "sweep", str(path), "--runs-dir", str(tmp_path / "runs")],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=300,
    )
    assert out.returncode == 2, out.stderr[-2000:]
    assert "stage 'bank': resources.actors=512 needs 512 CPUs, one per pool actor; the cluster has" in out.stderr
    assert "finished in" not in out.stdout  # no trial ran


def _bank_upstream(tmp: Path, config: SimConfig) -> InlineUpstream:
    root = tmp / "bank"
    root.mkdir()
    states = number_states([collect_episode(config=config, seed=1, episode=0, stride=4)], 3)
    write_bank(root / "bank.parquet", states, config=config, seed=1, labeller="human")
    return InlineUpstream(stage="bank", params={}, result={}, artifact_root=root)


def _model_upstream(tmp: Path, *, name: str = "teacher", seed: int = 0, result: dict | None = None) -> InlineUpstream:
    root = tmp / name
    (root / "model").mkdir(parents=True)
    (root / "model" / "model.pt").write_bytes(model_bytes(tmp, seed=seed, name="teacher"))
    return InlineUpstream(stage="teacher", params={}, result=result or {}, artifact_root=root, name=name)


def test_gathered_models_of_every_grid_point_are_judged_on_one_bank(tmp_path):
    names = ["teacher[label_fraction=0.1,seed=0]", "teacher[label_fraction=1,seed=0]"]
    ups = {n: _model_upstream(tmp_path, name=n, seed=i) for i, n in enumerate(names)}
    ctx = InlineContext(
        tmp_path / "ctx", upstreams={**ups, "bank": _bank_upstream(tmp_path, SimConfig.preset("smoke"))}
    )
    out = studies.evaluate_in_sim(ctx, mode="bank", models=("teacher",))
    assert out["models"] == ["teacher:label_fraction:0.1", "teacher:label_fraction:1"]
    pair = out["paired"]["teacher:label_fraction:1 vs teacher:label_fraction:0.1"]
    assert pair["n"] == 3 and out["teacher:label_fraction:1_attempts"] == 3
    logged = {k for metrics, _ in ctx.metrics for k in metrics}
    assert "paired/teacher:label_fraction:1 vs teacher:label_fraction:0.1/diff" in logged
    # the picks counted as each job finished: the trial's progress in the sweep's display
    assert ctx.progress[0] == (0, 6, "picks") and ctx.progress[-1] == (6, 6, "picks")
    assert [done for done, _, _ in ctx.progress] == sorted(done for done, _, _ in ctx.progress)
    # the same stage loads with the models gathered instead of needed
    text = STUDY.replace("needs: [teacher, proxy, bank]", "needs: [proxy, bank]\n    gather: [teacher]")
    assert load_study(_write(tmp_path, text)).stages["evaluate"].gather == ("teacher",)


def test_a_bank_from_another_cell_is_refused(tmp_path):
    other = SimConfig.preset("smoke", n_blocks=6)  # another cell than the smoke evaluation's
    ctx = InlineContext(
        tmp_path / "ctx", upstreams={"teacher": _model_upstream(tmp_path), "bank": _bank_upstream(tmp_path, other)}
    )
    with pytest.raises(
        ValueError, match=r"bank: the bank of stage 'bank' \(.*bank\.parquet\) was built in another cell"
    ):
        studies.evaluate_in_sim(ctx, mode="bank", models=("teacher",))
    assert not (ctx.artifact_root / "outcomes.parquet").exists()


def test_a_corrupt_bank_stops_the_evaluation_naming_the_state(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    up = _bank_upstream(tmp_path, SimConfig.preset("smoke"))
    path = up.artifact_root / "bank.parquet"
    table = pq.read_table(path)
    masses = table.column("mass_kg").to_pylist()
    masses[-1] = -1.0  # a block of the last state
    pq.write_table(
        table.set_column(table.schema.get_field_index("mass_kg"), "mass_kg", pa.array(masses)).replace_schema_metadata(
            table.schema.metadata
        ),
        path,
    )
    ctx = InlineContext(tmp_path / "ctx", upstreams={"teacher": _model_upstream(tmp_path), "bank": up})
    with pytest.raises(ValueError, match=r"bank\.parquet: state 2: a block has .*mass <= 0"):
        studies.evaluate_in_sim(ctx, mode="bank", models=("teacher",))


GATHERED = """\
name: eval-pairs
scale: smoke
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {n_human: 10, n_robot: 10}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    grid: {label_fraction: [0.1, 1.0]}
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 20}
  evaluate:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [teacher]
    params: {mode: bank, models: [teacher], pairs: [[teacher:label_fraction:1, teacher:label_fraction:0.1]]}
"""


@pytest.mark.parametrize(
    ("pair", "words"),
    [
        (
            "[teacher:label_fraction:0.5, teacher:label_fraction:0.1]",
            "label_fraction=0.5 is not in the grid of 'teacher'; allowed: 0.1, 1",
        ),
        ("[teacher:lf:1, teacher:label_fraction:0.1]", "'teacher' has no grid parameter 'lf'; it has label_fraction"),
        ("[student:label_fraction:1, teacher:label_fraction:0.1]", "'student' is not one of the models ['teacher']"),
        ("[teacher, teacher:label_fraction:0.1]", "a gathered model is named stage:param:value"),
    ],
)
def test_a_pair_outside_the_grid_is_refused_naming_the_allowed_values(tmp_path, pair, words):
    good = load_study(_write(tmp_path, GATHERED))
    assert good.stages["evaluate"].params["pairs"] == [["teacher:label_fraction:1", "teacher:label_fraction:0.1"]]
    text = GATHERED.replace("[[teacher:label_fraction:1, teacher:label_fraction:0.1]]", f"[{pair}]")
    with pytest.raises(SpecError) as info:
        load_study(_write(tmp_path, text))
    assert "stages.evaluate.params.pairs[0]" in str(info.value) and words in str(info.value), str(info.value)


def test_pairs_choose_which_differences_are_reported(tmp_path):
    names = ["teacher[label_fraction=0.1,seed=0]", "teacher[label_fraction=1,seed=0]"]
    ups = {n: _model_upstream(tmp_path, name=n, seed=i) for i, n in enumerate(names)}
    ctx = InlineContext(
        tmp_path / "ctx", upstreams={**ups, "bank": _bank_upstream(tmp_path, SimConfig.preset("smoke"))}
    )
    out = studies.evaluate_in_sim(
        ctx, mode="bank", models=("teacher",), pairs=[["teacher:label_fraction:0.1", "teacher:label_fraction:1"]]
    )
    assert list(out["paired"]) == ["teacher:label_fraction:0.1 vs teacher:label_fraction:1"]


def test_every_pair_gets_the_proxys_difference_in_each_protocol_and_statistic(tmp_path):
    # a student has its teacher-angle rates (the paper's protocol); a teacher is judged at the human angle in both
    trained = {
        "teacher": {"proxy_success_rate": 0.60, "proxy_success_rate_ema": 0.55},
        "student": {
            "proxy_success_rate": 0.70,
            "proxy_success_rate_ema": 0.62,
            "teacher_angle_proxy_success_rate": 0.75,
            "teacher_angle_proxy_success_rate_ema": 0.66,
        },
    }
    ups = {n: _model_upstream(tmp_path, name=n, seed=i, result=trained[n]) for i, n in enumerate(trained)}
    ctx = InlineContext(
        tmp_path / "ctx", upstreams={**ups, "bank": _bank_upstream(tmp_path, SimConfig.preset("smoke"))}
    )
    out = studies.evaluate_in_sim(ctx, mode="bank", models=("teacher", "student"))
    pair = out["paired"]["student vs teacher"]
    assert pair["proxy_human_last"] == pytest.approx(0.10) and pair["proxy_teacher_last"] == pytest.approx(0.15)
    assert pair["proxy_human_ema"] == pytest.approx(0.07) and pair["proxy_teacher_ema"] == pytest.approx(0.11)
    logged = {k: v for metrics, _ in ctx.metrics for k, v in metrics.items()}
    assert logged["paired/student vs teacher/proxy_teacher_last"] == pytest.approx(0.15)
    only = studies.evaluate_in_sim(
        InlineContext(tmp_path / "ctx2", upstreams=ctx.upstreams),
        mode="bank",
        models=("teacher", "student"),
        proxy_protocols=["teacher"],
        proxy_statistics=["ema"],
    )
    assert {k for k in only["paired"]["student vs teacher"] if k.startswith("proxy_")} == {"proxy_teacher_ema"}
    with pytest.raises(ValueError, match="proxy_statistics: 'mean' is not one; allowed: last, ema"):
        studies.evaluate_in_sim(ctx, mode="bank", models=("teacher", "student"), proxy_statistics=["mean"])

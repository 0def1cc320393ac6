"""The step functions of the paper's pipeline, run in-process with a tiny ctx at smoke scale."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from grasping import step_base, step_data, student_steps, studies
from grasping.data import read_dataset
from tests.inline_ctx import InlineContext

RERUN = Path(sys.executable).with_name("rerun")


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("pipeline")
    out = {}

    data = InlineContext(root / "data")
    out["data"] = studies.collect_sim_dataset(data, n_human=40, n_robot=40)
    up = {"data": data.as_upstream("data", out["data"])}

    proxy = InlineContext(root / "proxy", upstreams=dict(up))
    out["proxy"] = studies.train_affordance(proxy, epochs=1)
    up["proxy"] = proxy.as_upstream("proxy", out["proxy"])

    teacher = InlineContext(root / "teacher", upstreams=dict(up))
    out["teacher"] = studies.train_teacher(teacher, label_fraction=0.5, epochs=1)
    up["teacher"] = teacher.as_upstream("teacher", out["teacher"])

    labels = InlineContext(root / "labels", upstreams=dict(up))
    out["pseudo_labels"] = studies.pseudo_label(labels, angles_sampled=4, top_n=2)
    up["pseudo_labels"] = labels.as_upstream("pseudo_labels", out["pseudo_labels"])

    student = InlineContext(root / "student", upstreams=dict(up))
    out["student"] = studies.train_student(student, epochs=1)
    up["student"] = student.as_upstream("student", out["student"])

    evaluate = InlineContext(root / "evaluate", upstreams=dict(up))
    out["evaluate"] = studies.evaluate_in_sim(evaluate, picks=6, record_episodes=1, score_with_proxy=True)
    return out, {"data": data, "proxy": proxy, "teacher": teacher, "labels": labels, "evaluate": evaluate}


def test_collected_dataset_has_both_sources_and_disjoint_splits(pipeline):
    out, ctxs = pipeline
    assert out["data"]["n_human"] == 40 and out["data"]["n_robot"] == 40
    table = read_dataset(ctxs["data"].artifact_root / "dataset")
    assert len(table) == 80 and set(table.source) == {"human", "robot"}
    import json

    splits = json.loads((ctxs["data"].artifact_root / "splits.json").read_text())
    seen = [set(v) for v in splits.values()]
    assert sum(len(s) for s in seen) == len(set().union(*seen)) == len(table.scenes())


def test_every_step_that_makes_a_model_labels_or_a_judgement_declares_its_role(pipeline):
    """Readers of runs (the report) group stages by the role a result declares, never by metric names."""
    out, _ = pipeline
    declared = {name: out[name].get("role") for name in ("proxy", "teacher", "pseudo_labels", "student", "evaluate")}
    assert declared == {
        "proxy": "proxy",
        "teacher": "teacher",
        "pseudo_labels": "pseudo_labels",
        "student": "student",
        "evaluate": "evaluation",
    }


def test_teacher_uses_its_label_fraction(pipeline):
    out, _ = pipeline
    assert 0 < out["teacher"]["n_labels"] < 40
    assert 0.0 <= out["teacher"]["proxy_success_rate"] <= 1.0


def test_pseudo_labels_are_teacher_successes_top_n(pipeline):
    out, ctxs = pipeline
    labels = read_dataset(ctxs["labels"].artifact_root / "labels")
    assert set(labels.source) == {"teacher"} and labels.success.all()
    assert out["pseudo_labels"]["n_scenes"] < len(labels) <= 2 * out["pseudo_labels"]["n_scenes"]


def test_evaluation_counts_picks_and_records_an_episode(pipeline):
    out, ctxs = pipeline
    result = out["evaluate"]
    for name in ("teacher", "student"):
        assert result[f"{name}_attempts"] == 6
        assert 0.0 <= result[f"{name}_success_rate"] <= 1.0
    # the proxy's verdict on every executed pick, against the simulated outcome
    assert result["proxy_picks"] == 12
    assert 0.0 <= result["proxy_accuracy"] <= 1.0 and 0.0 <= result["proxy_balanced_accuracy"] <= 1.0
    successes = round(sum(result[f"{n}_success_rate"] * result[f"{n}_attempts"] for n in ("teacher", "student")))
    if 0 < successes < 12:  # the ranking is defined where both outcomes occur
        assert 0.0 <= result["proxy_auc"] <= 1.0
    else:
        assert "proxy_auc" not in result
    assert ctxs["evaluate"].episodes, "no episode recorded"
    for rrd in ctxs["evaluate"].episodes:
        subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], check=True, capture_output=True)


def test_student_can_weight_labels_by_teacher_score(pipeline, tmp_path):
    """The top-n variant beyond the paper: labels resampled by the teacher's confidence in each."""
    import numpy as np

    _, ctxs = pipeline
    scores = np.load(ctxs["labels"].artifact_root / step_data.LABEL_SCORES)
    labels = read_dataset(ctxs["labels"].artifact_root / "labels")
    assert len(scores) == len(labels) and np.all((scores > 0) & (scores <= 1))
    up = {name: ctxs[name].as_upstream(name, {}) for name in ("data",)}
    up["pseudo_labels"] = ctxs["labels"].as_upstream("pseudo_labels", {})
    up["proxy"] = ctxs["proxy"].as_upstream("proxy", {})
    ctx = InlineContext(tmp_path / "student", upstreams=up)
    result = studies.train_student(ctx, epochs=1, weighting="teacher_score")
    assert result["n_train"] == len(labels)
    # one label per scene and step (the released code's top-n training), weighted within each scene
    drawn = studies.train_student(
        InlineContext(tmp_path / "student-per-scene", upstreams=up),
        epochs=1,
        weighting="teacher_score",
        label_draw="one_per_scene",
    )
    assert drawn["n_train"] == len(labels)


def test_pseudo_labels_do_not_depend_on_the_engine_or_batching(pipeline, tmp_path):
    """Inline and streamed (map_batches, as Ray Data runs it) labelling give the same labels."""
    import numpy as np

    _, ctxs = pipeline
    up = {"data": ctxs["data"].as_upstream("data", {}), "teacher": ctxs["teacher"].as_upstream("teacher", {})}
    tables = {}
    for engine in ("inline", "ray_data"):
        ctx = InlineContext(tmp_path / engine, upstreams=dict(up))
        result = studies.pseudo_label(ctx, angles_sampled=4, top_n=2, engine=engine)
        assert result["engine"] == engine
        tables[engine] = (
            read_dataset(ctx.artifact_root / "labels"),
            np.load(ctx.artifact_root / step_data.LABEL_SCORES),
        )
    (a, sa), (b, sb) = tables["inline"], tables["ray_data"]
    assert list(a.scene_id) == list(b.scene_id)
    assert (a.row == b.row).all() and (a.col == b.col).all() and (a.angle_index == b.angle_index).all()
    np.testing.assert_allclose(sa, sb, rtol=1e-6)


def test_label_sets_give_each_studys_labels_from_one_pass(pipeline, tmp_path):
    """``label_sets`` then ``select_pseudo_labels`` write what a ``pseudo_label`` trial with the same K
    and n writes (labels, scores, result), from one teacher pass for several K and n."""
    import numpy as np

    _, ctxs = pipeline
    up = {"data": ctxs["data"].as_upstream("data", {}), "teacher": ctxs["teacher"].as_upstream("teacher", {})}
    sets = InlineContext(tmp_path / "sets", upstreams=dict(up))
    params = {"angle_counts": [2, 4], "top_n": 2}
    made = studies.label_sets(sets, **params)
    sets.log_params(params)  # as the platform does: a downstream trial reads them
    assert made["n_labels"] > made["n_scenes"] and (sets.artifact_root / step_data.LABEL_SETS).is_file()
    for k, n in ((4, 2), (2, 1), (2, 2)):
        own = InlineContext(tmp_path / f"own{k}{n}", upstreams=dict(up))
        mine = studies.pseudo_label(own, angles_sampled=k, top_n=n)
        taken = InlineContext(
            tmp_path / f"taken{k}{n}",
            upstreams={"data": up["data"], "label_sets": sets.as_upstream("label_sets", made)},
        )
        theirs = studies.select_pseudo_labels(taken, angles_sampled=k, top_n=n)
        assert mine.keys() == theirs.keys() and mine["n_labels"] == theirs["n_labels"]
        assert mine["mean_teacher_score"] == pytest.approx(theirs["mean_teacher_score"], rel=1e-5)
        a, b = read_dataset(own.artifact_root / "labels"), read_dataset(taken.artifact_root / "labels")
        assert list(a.scene_id) == list(b.scene_id) and (a.row == b.row).all() and (a.col == b.col).all()
        assert (a.angle_index == b.angle_index).all()
        np.testing.assert_allclose(
            np.load(own.artifact_root / step_data.LABEL_SCORES),
            np.load(taken.artifact_root / step_data.LABEL_SCORES),
            rtol=1e-5,
        )
    for bad in ({"angles_sampled": 8, "top_n": 1}, {"angles_sampled": 4, "top_n": 3}):
        with pytest.raises(ValueError, match=r"labelled angle counts \[2, 4\] with top_n up to 2"):
            studies.select_pseudo_labels(taken, **bad)
    with pytest.raises(ValueError, match=r"angle_counts=\[4, 65\]: at most the 64 angles of scale 'smoke'"):
        studies.label_sets(sets, angle_counts=[4, 65])


def test_a_teacher_replicate_draws_other_labels_and_its_student_follows(pipeline, tmp_path):
    """``replicate`` re-trains on the same dataset with another labelled subset and initialisation;
    replicate 0 is the trial as it was before replicates existed."""
    _, ctxs = pipeline
    up = {name: ctxs[name].as_upstream(name, {}) for name in ("data", "proxy")}
    weights = {}
    for name, replicate in (("r0", 0), ("r1", 1)):
        ctx = InlineContext(tmp_path / name, upstreams=dict(up))
        studies.train_teacher(ctx, label_fraction=0.5, epochs=1, replicate=replicate)
        weights[name] = torch.load(ctx.artifact_root / step_base.MODEL_FILE, weights_only=False)
    base = torch.load(ctxs["teacher"].artifact_root / step_base.MODEL_FILE, weights_only=False)

    def same(a, b) -> bool:
        sa, sb = a["state_dict"], b["state_dict"]
        return all(torch.equal(sa[k], sb[k]) for k in sa)

    assert same(weights["r0"], base) and not same(weights["r1"], base)


def test_a_student_replicate_retrains_from_the_same_labels(pipeline, tmp_path):
    """A student's own ``replicate`` > 0 is another initialisation on the same pseudo-labels; replicate 0
    is the student as it was."""
    _, ctxs = pipeline
    up = {name: ctxs[name].as_upstream(name, {}) for name in ("data", "proxy", "teacher")}
    up["pseudo_labels"] = ctxs["labels"].as_upstream("pseudo_labels", {})
    weights = {}
    for name, replicate in (("r0", 0), ("r1", 1)):
        ctx = InlineContext(tmp_path / name, upstreams=dict(up))
        studies.train_student(ctx, epochs=1, replicate=replicate)
        weights[name] = torch.load(ctx.artifact_root / step_base.MODEL_FILE, weights_only=False)["state_dict"]
    again = InlineContext(tmp_path / "r0-again", upstreams=dict(up))
    studies.train_student(again, epochs=1)
    base = torch.load(again.artifact_root / step_base.MODEL_FILE, weights_only=False)["state_dict"]
    assert all(torch.equal(weights["r0"][k], base[k]) for k in base)
    assert not all(torch.equal(weights["r1"][k], base[k]) for k in base)


def test_the_student_is_also_judged_at_its_teachers_angles(pipeline):
    """The paper's protocol: a student is judged at the angle its teacher chose among the K it sampled
    (the n-th label for top-n), beside the human-labelled angle the teacher is judged at."""
    import json

    import numpy as np

    from grasping.learning.persist import load_model
    from grasping.policy import affordance_maps
    from grasping.presets import scale

    out, ctxs = pipeline
    assert 0.0 <= out["student"]["teacher_angle_proxy_success_rate"] <= 1.0
    assert "teacher_angle_proxy_success_rate_ema" in out["student"]
    smoke = scale("smoke")
    table = read_dataset(ctxs["data"].artifact_root / "dataset", load_rgb=False)
    splits = json.loads((ctxs["data"].artifact_root / "splits.json").read_text())
    val = table.select(scene_ids=splits["val"]).select(source="human")
    teacher_path = ctxs["teacher"].artifact_root / step_base.MODEL_FILE
    student_ctx = InlineContext(
        ctxs["labels"].root.parent / "judge", upstreams={"data": ctxs["data"].as_upstream("data", {})}
    )
    # with all 64 angles and one label, the teacher's choice is its argmax over every angle
    judged = student_steps._at_teacher_angles(
        student_ctx, smoke, val, teacher_path=teacher_path, angles_sampled=64, top_n=1
    )
    teacher = load_model(teacher_path)
    mask = smoke.sim.workspace.graspable_mask()
    for depth, angle in zip(judged.depth, judged.angle_index):
        maps = affordance_maps(teacher, np.array(depth), list(range(64)))
        maps[:, ~mask] = -np.inf
        assert int(angle) == int(np.unravel_index(np.argmax(maps), maps.shape)[0])
    # with one angle sampled, the teacher has no choice: the angle is the scene's one draw
    one = student_steps._at_teacher_angles(
        student_ctx, smoke, val, teacher_path=teacher_path, angles_sampled=1, top_n=1
    )
    assert len(one) == len(val) and list(one.scene_id) == list(val.scene_id)


def test_the_online_student_step_trains_and_is_judged_both_ways(pipeline):
    """The released code's recipe as a step: the teacher labels each batch; no pseudo-label stage."""
    from grasping.learning.persist import read_model_file

    out, ctxs = pipeline
    up = {name: ctxs[name].as_upstream(name, out[name]) for name in ("data", "proxy", "teacher")}
    student = InlineContext(ctxs["labels"].root.parent / "online", upstreams=dict(up))
    result = studies.train_student_online(student, angles_sampled=4, top_n=2, epochs=1)
    assert result["role"] == "student" and 0.0 <= result["teacher_angle_proxy_success_rate"] <= 1.0
    assert 0.0 <= result["proxy_success_rate"] <= 1.0 and result["n_train"] == out["pseudo_labels"]["n_scenes"]
    meta = read_model_file(student.artifact_root / step_base.MODEL_FILE)["meta"]
    assert meta["role"] == "student" and meta["labels"] == "online" and meta["top_n"] == 2


LABEL_FRACTION = Path(__file__).resolve().parents[1] / "experiments" / "label_fraction.yaml"


@pytest.mark.parametrize(
    ("old", "new", "field", "words"),
    [
        (
            "label_fraction: [0.01,",
            "label_fraction: [0,",
            "stages.teacher.grid.label_fraction[0]",
            ["0 does not fit label_fraction: float > 0 and <= 1 of grasping.studies:train_teacher"],
        ),
        ("label_fraction: [0.01,", "label_fraction: [1.5,", "stages.teacher.grid.label_fraction[0]", ["<= 1"]),
        (
            "needs: [data, proxy]\n    grid:",
            "needs: [data, proxy]\n    params: {replicate: -1}\n    grid:",
            "stages.teacher.params.replicate",
            ["-1 does not fit replicate: int >= 0"],
        ),
        (
            "params: {angles_sampled: 16, top_n: 1}",
            "params: {angles_sampled: 16, top_n: 0}",
            "stages.pseudo_labels.params.top_n",
            ["0 does not fit top_n: int >= 1"],
        ),
        (
            "params: {angles_sampled: 16, top_n: 1}",
            "params: {angles_sampled: 16, engine: spark}",
            "stages.pseudo_labels.params.engine",
            ["'auto' or 'inline' or 'ray_data'"],
        ),
        (
            "needs: [data, proxy, teacher, pseudo_labels]",
            "needs: [data, proxy, teacher, pseudo_labels]\n    params: {weighting: loudest}",
            "stages.student.params.weighting",
            ["'uniform' or 'teacher_score'"],
        ),
        (
            "params: {n_states: 1000, stride: 3}",
            "params: {n_states: 0, stride: 3}",
            "stages.bank.params.n_states",
            ["0 does not fit n_states: int >= 1"],
        ),
        (
            "params: {n_states: 1000, stride: 3}",
            "params: {n_states: 10, labeller: oracle}",
            "stages.bank.params.labeller",
            ["'human' or 'robot'"],
        ),
    ],
    ids=["fraction 0", "fraction 1.5", "replicate", "top_n", "engine", "weighting", "n_states", "labeller"],
)
def test_a_steps_signature_refuses_out_of_range_values_when_the_file_loads(tmp_path, old, new, field, words):
    """The ranges live in the steps' signatures, so a study file is refused at load, at the value's line."""
    from ablations.spec import SpecError, load_study

    text = LABEL_FRACTION.read_text()
    assert old in text
    path = tmp_path / "label_fraction.yaml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(SpecError) as info:
        load_study(path)
    message = str(info.value)
    needle = next(row for row in new.split("\n") if row not in old.split("\n"))  # the line the value is on
    line = next(i for i, row in enumerate(path.read_text().splitlines(), 1) if needle in row)
    assert message.startswith(f"{path}:{line}: {field}: "), message
    for word in words:
        assert word in message, message

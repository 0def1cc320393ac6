"""The study files of ``experiments/`` load and plan as shipped, and share what experiments/README.md
says they share: one dataset, one proxy and the teachers, by content key."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from ablations.plan import build_plan
from ablations.spec import load_study

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
SIMULATED = ("label_fraction", "label_fraction_replicates", "angles_sampled", "top_n", "top_n_every_label", "sim_eval")


@pytest.mark.parametrize("path", sorted(EXPERIMENTS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_study_file_plans(path: Path):
    plan = build_plan(load_study(path))
    assert plan.study.name == path.stem and plan.trials


def test_simulated_studies_share_the_dataset_proxy_and_teachers():
    plans = {name: build_plan(load_study(EXPERIMENTS / f"{name}.yaml")) for name in SIMULATED}
    for stage in ("data", "proxy"):
        keys = {t.key for plan in plans.values() for t in plan.of_stage(stage)}
        assert len(keys) == 1, f"{stage}: {len(keys)} distinct trials across {SIMULATED}"
    teachers = {t.key: t.labels for t in plans["label_fraction"].of_stage("teacher")}
    for name in ("angles_sampled", "top_n", "sim_eval"):
        assert {t.key for t in plans[name].of_stage("teacher")} <= set(teachers), name

    # the angles and top-n studies label once: one label_sets trial, from which each takes its sets;
    # the 16-angle top-1 labels (and the student trained on every label) are one trial in all of them
    def at(name: str, stage: str, param: str, value: float) -> set[str]:
        return {t.key for t in plans[name].of_stage(stage) if t.labels[param] == value}

    sharing = ("angles_sampled", "top_n", "top_n_every_label")
    assert len({t.key for name in sharing for t in plans[name].of_stage("label_sets")}) == 1
    for stage in ("pseudo_labels", "student"):
        assert at("angles_sampled", stage, "angles_sampled", 16) == at("top_n_every_label", stage, "top_n", 1), stage
    assert at("top_n", "pseudo_labels", "top_n", 1) == at("angles_sampled", "pseudo_labels", "angles_sampled", 16)
    assert not at("top_n", "student", "top_n", 1) & at("angles_sampled", "student", "angles_sampled", 16)
    assert {t.params.get("label_draw") for t in plans["top_n"].trials if t.stage.startswith("student")} == {
        "one_per_scene"
    }
    # every study judged by paired picks judges on the one bank (built once), its own stage's models
    judged = ("label_fraction", "label_fraction_replicates", "angles_sampled", "top_n")
    assert len({t.key for name in (*judged, "sim_eval") for t in plans[name].of_stage("bank")}) == 1
    for name in judged:
        (evaluation,) = plans[name].of_stage("judged")
        assert evaluation.params["mode"] == "bank" and len(evaluation.upstream) > 4, name
    # the decisive subset is label_fraction's own replicate 0 (nothing retrained), judged on the same bank
    decisive = build_plan(load_study(EXPERIMENTS / "label_fraction_decisive.yaml"))
    trained = {t.key for t in decisive.trials if t.stage != "judged"}
    assert trained <= {t.key for t in plans["label_fraction"].trials}, "label_fraction_decisive retrains"
    assert {t.key for t in decisive.of_stage("bank")} == {t.key for t in plans["label_fraction"].of_stage("bank")}
    # the replicates are new teachers (replicate 0 is label_fraction's own), each file its own, on one bank
    assert not {t.key for t in plans["label_fraction_replicates"].of_stage("teacher")} & set(teachers)
    third = build_plan(load_study(EXPERIMENTS / "label_fraction_replicate2.yaml"))
    for stage in ("data", "proxy", "bank"):
        assert {t.key for t in third.of_stage(stage)} == {t.key for t in plans["label_fraction"].of_stage(stage)}
    seen = set(teachers) | {t.key for t in plans["label_fraction_replicates"].of_stage("teacher")}
    assert {t.labels["replicate"] for t in third.of_stage("teacher")} == {2}
    assert not {t.key for t in third.of_stage("teacher")} & seen
    # the student replicates retrain from their study's own pseudo-labels; every student is new
    for name in ("top_n", "angles_sampled"):
        reps = build_plan(load_study(EXPERIMENTS / f"{name}_replicates.yaml"))
        assert {t.key for t in reps.of_stage("pseudo_labels")} == {t.key for t in plans[name].of_stage("pseudo_labels")}
        students = [t for t in reps if t.stage.startswith("student")]
        assert students and all(t.params["replicate"] == 1 for t in students)
        assert not {t.key for t in students} & {t.key for t in plans[name].trials}
        assert len(students) == sum(t.stage.startswith("student") for t in plans[name].trials)
    distinct = {t.key for plan in plans.values() for t in plan.trials}
    assert len(distinct) < sum(len(plan.trials) for plan in plans.values())


def test_the_epochs_study_pins_every_epoch_count_it_measures():
    """training_epochs.yaml chose the cpu preset; it must go on measuring the same curve under it."""
    study = build_plan(load_study(EXPERIMENTS / "training_epochs.yaml"))

    def epochs(stage: str) -> dict[float, int]:
        return {t.labels["label_fraction"]: t.params["epochs"] for t in study.of_stage(stage)}

    assert epochs("teacher") == {0.05: 4, 0.1: 4, 1.0: 4}
    assert epochs("teacher_long") == {1.0: 8}
    assert epochs("student") == {0.05: 2, 0.1: 2, 1.0: 2}
    assert epochs("student_4") == {0.05: 4, 0.1: 4, 1.0: 4}
    assert epochs("student_long") == {0.1: 8}
    # every student learns from the 4-epoch teachers' labels
    labels = {t.key for t in study.of_stage("pseudo_labels")}
    for stage in ("student", "student_4", "student_long"):
        assert {t.upstream["pseudo_labels"] for t in study.of_stage(stage)} <= labels
    teachers = {t.key for t in study.of_stage("teacher")}
    assert {t.upstream["teacher"] for t in study.of_stage("pseudo_labels")} == teachers


def test_the_longer_proxy_judges_replicate_zeros_own_models():
    decisive = build_plan(load_study(EXPERIMENTS / "label_fraction_decisive.yaml"))
    variant = build_plan(load_study(EXPERIMENTS / "proxy_epochs.yaml"))
    new = [t for t in variant.trials if t.key not in {d.key for d in decisive.trials}]
    assert sorted(t.stage for t in new) == ["judged", "proxy_long"]
    (longer,) = variant.of_stage("proxy_long")
    (judged,) = variant.of_stage("judged")
    assert longer.params["epochs"] == 16 and judged.upstream["proxy"] == longer.key
    assert {t.key for t in variant.of_stage("proxy")} == {t.key for t in decisive.of_stage("proxy")}


def _pair_across():
    spec = importlib.util.spec_from_file_location("pair_across", EXPERIMENTS / "pair_across.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pair_across_renames_a_variants_model_in_one_arm_and_refuses_a_collision():
    import pandas as pd

    pa = _pair_across()
    four = "student_4:label_fraction:0.1:epochs:4"
    renames = pa.parse_renames(
        [f"r0:{four}=student:label_fraction:0.1", f"r0:student:label_fraction:0.1={four}"], ["r0", "r1"]
    )
    picks = pd.DataFrame({"model": [four, "student:label_fraction:0.1", "teacher:label_fraction:1"], "unit": [0, 0, 0]})
    swapped = pa.renamed(picks, renames["r0"], arm="r0")
    assert list(swapped.model) == ["student:label_fraction:0.1", four, "teacher:label_fraction:1"]
    with pytest.raises(ValueError, match="'student:label_fraction:0.1' too"):
        pa.renamed(picks, {four: "student:label_fraction:0.1"}, arm="r0")
    with pytest.raises(ValueError, match="arm 'r0' has no model 'student:label_fraction:0.5'"):
        pa.renamed(picks, {"student:label_fraction:0.5": "x"}, arm="r0")
    with pytest.raises(ValueError, match="no arm 'r2'; the arms are r0, r1"):
        pa.parse_renames(["r2:a=b"], ["r0", "r1"])
    with pytest.raises(ValueError, match="expected ARM:FROM=TO"):
        pa.parse_renames(["r0:student"], ["r0", "r1"])


def test_pair_across_reads_a_studys_newest_evaluation_or_the_one_named():
    pa = _pair_across()
    found = [("old", 100), ("new", 200)]
    assert pa.choose_evaluation("s", found, None) == "new"
    assert pa.choose_evaluation("s", found, "old") == "old"
    with pytest.raises(ValueError, match="no finished evaluation 'gone'; it has new, old"):
        pa.choose_evaluation("s", found, "gone")
    with pytest.raises(ValueError, match="study 's' has no finished evaluation"):
        pa.choose_evaluation("s", [], None)


def test_the_teacher_steps_variant_relabels_and_retrains_only_from_its_longer_teacher():
    decisive = build_plan(load_study(EXPERIMENTS / "label_fraction_decisive.yaml"))
    variant = build_plan(load_study(EXPERIMENTS / "teacher_steps.yaml"))
    new = sorted(t.stage for t in variant.trials if t.key not in {d.key for d in decisive.trials})
    assert new == ["judged", "pseudo_labels_long", "student_long", "teacher_long"]
    (teacher,) = variant.of_stage("teacher_long")
    (labels,) = variant.of_stage("pseudo_labels_long")
    (student,) = variant.of_stage("student_long")
    assert teacher.params["epochs"] == 30 and teacher.labels["label_fraction"] == 0.1
    assert labels.upstream["teacher"] == teacher.key
    assert student.upstream["pseudo_labels"] == labels.key and "epochs" not in student.params


def test_the_paper_epochs_variant_adds_only_the_all_labels_teachers_30_epochs_and_what_follows():
    known = {
        t.key
        for name in ("label_fraction_decisive", "teacher_steps")
        for t in build_plan(load_study(EXPERIMENTS / f"{name}.yaml")).trials
    }
    variant = build_plan(load_study(EXPERIMENTS / "paper_epochs.yaml"))
    new = [t for t in variant.trials if t.key not in known]
    assert sorted(t.stage for t in new) == ["judged", "pseudo_labels_long", "student_long", "teacher_long"]
    by_stage = {t.stage: t for t in new}
    assert by_stage["teacher_long"].params["epochs"] == 30 and by_stage["teacher_long"].labels["label_fraction"] == 1
    assert by_stage["pseudo_labels_long"].upstream["teacher"] == by_stage["teacher_long"].key
    assert by_stage["student_long"].upstream["pseudo_labels"] == by_stage["pseudo_labels_long"].key
    assert all(t.params["epochs"] == 30 for t in variant.of_stage("teacher_long"))  # both fractions at 30


def test_the_cpu96_angles_variant_is_the_angles_study_at_another_scale():
    base = build_plan(load_study(EXPERIMENTS / "angles_sampled.yaml"))
    variant = build_plan(load_study(EXPERIMENTS / "angles_sampled_cpu96.yaml"))
    assert variant.scale == "cpu96" and base.scale == "cpu"
    assert [(t.stage, t.labels, t.params) for t in variant.trials] == [
        (t.stage, t.labels, t.params) for t in base.trials
    ]
    assert not {t.key for t in variant.trials} & {t.key for t in base.trials}  # nothing of the cpu study is reused


def test_the_proxy_refit_file_is_paper_epochs_and_one_refit_of_its_judged_picks():
    paper = build_plan(load_study(EXPERIMENTS / "paper_epochs.yaml"))
    refit = build_plan(load_study(EXPERIMENTS / "proxy_policy_picks.yaml"))
    new = [t for t in refit.trials if t.key not in {p.key for p in paper.trials}]
    assert [t.stage for t in new] == ["refit"]
    (judged,) = paper.of_stage("judged")
    assert new[0].upstream["judged"] == judged.key and new[0].params["holdout"] == 0.5

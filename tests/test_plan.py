"""The trial DAG: lineage-consistent combinations, seeds flowing down, stable content keys."""

from __future__ import annotations

import textwrap
from pathlib import Path

from ablations.plan import build_plan, trial_key
from ablations.spec import load_study

STUDY = """\
name: plan-test
seeds: [0, 1]
stages:
  data:
    step: tests.toy_steps:make_data
    grid: {n: [3, 4]}
  train:
    step: tests.toy_steps:train
    needs: [data]
    grid: {lr: [0.1, 0.5]}
  distill:
    step: tests.toy_steps:distill
    needs: [train]
    grid: {k: [1, 2, 3]}
  evaluate:
    step: tests.toy_steps:evaluate
    needs: [train, distill]
"""


def plan_of(tmp_path: Path, text: str = STUDY, name: str = "study.yaml", **kw):  # noqa: ANN201
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return build_plan(load_study(path), **kw)


def test_counts_follow_lineage_consistency(tmp_path: Path) -> None:
    plan = plan_of(tmp_path)
    counts = {s: len(plan.of_stage(s)) for s in ("data", "train", "distill", "evaluate")}
    # data: 2 n x 2 seeds; train: x2 lr; distill: x3 k; evaluate: one per (train, distill of that train),
    # not the 8 x 24 product of all trains and all distills.
    assert counts == {"data": 4, "train": 8, "distill": 24, "evaluate": 24}
    assert len(plan) == 60
    assert len({t.key for t in plan}) == 60


def test_each_trial_reads_one_consistent_lineage(tmp_path: Path) -> None:
    plan = plan_of(tmp_path)
    for ev in plan.of_stage("evaluate"):
        train, distill = plan[ev.upstream["train"]], plan[ev.upstream["distill"]]
        assert distill.upstream["train"] == train.key
        assert ev.lineage["data"] == train.upstream["data"]
        # Seeds flow down from the root: no trial mixes replicates.
        assert ev.seed == train.seed == distill.seed == plan[ev.lineage["data"]].seed
        assert ev.params == {}  # evaluate has no grid: its params are only its own
    for t in plan:
        assert all(plan[k].stage == s for s, k in t.lineage.items())
        # Upstreams come before their dependants in plan order.
        assert all(plan.trials.index(plan[k]) < plan.trials.index(t) for k in t.upstream.values())


def test_names_show_lineage_values_and_seed(tmp_path: Path) -> None:
    plan = plan_of(tmp_path)
    names = [t.name for t in plan]
    assert "data[n=3,seed=0]" in names
    assert "train[n=4,lr=0.5,seed=1]" in names
    assert "evaluate[n=3,lr=0.1,k=2,seed=0]" in names
    assert len(set(names)) == len(names)
    tr = next(t for t in plan if t.name == "train[n=4,lr=0.5,seed=1]")
    assert tr.params == {"lr": 0.5} and tr.seed == 1
    assert tr.logged_params == {"lr": 0.5, "seed": 1}


def test_clashing_grid_names_are_qualified(tmp_path: Path) -> None:
    text = """\
    name: clash
    stages:
      data:
        step: tests.toy_steps:make_data
        grid: {salt: [a, b]}
        params: {n: 2}
      train:
        step: tests.toy_steps:train
        needs: [data]
        grid: {salt: [x]}
        params: {lr: 0.1}
    """
    plan = plan_of(tmp_path, text)
    assert {t.name for t in plan.of_stage("train")} == {
        "train[data.salt=a,train.salt=x,seed=0]",
        "train[data.salt=b,train.salt=x,seed=0]",
    }


def test_keys_are_stable_and_sensitive(tmp_path: Path) -> None:
    base = {t.name: t.key for t in plan_of(tmp_path)}
    # Same content from another file (and another description) -> the same keys.
    moved = STUDY.replace("name: plan-test", "name: plan-test\ndescription: moved")
    assert {t.name: t.key for t in plan_of(tmp_path, moved, "other.yaml")} == base

    # A changed grid value changes that stage's keys and everything downstream, nothing upstream.
    changed = {t.name: t.key for t in plan_of(tmp_path, STUDY.replace("[0.1, 0.5]", "[0.1, 0.6]"), "c.yaml")}
    for name, key in base.items():
        if name.startswith("data"):
            assert changed[name] == key
        elif "lr=0.1" in name:
            assert changed[name] == key  # the lr=0.1 branch is untouched
        else:
            assert name not in changed  # lr=0.5 trials are now lr=0.6 ones
    lr06 = [n for n in changed if "lr=0.6" in n]
    assert lr06 and all(changed[n] not in base.values() for n in lr06)

    # An upstream param change propagates: data params -> every key changes.
    up = plan_of(tmp_path, STUDY.replace("    grid: {n: [3, 4]}", "    grid: {n: [3, 4]}\n    params: {offset: 1.0}"), "u.yaml")
    assert not {t.key for t in up} & set(base.values())

    # Scale is part of the key.
    assert not {t.key for t in plan_of(tmp_path, scale="cpu")} & set(base.values())


def test_trial_key_function() -> None:
    k = trial_key(step="m:f", params={"a": 1, "b": [1, 2]}, seed=0, scale="smoke", upstream_keys=["x", "y"])
    assert k == trial_key(step="m:f", params={"b": [1, 2], "a": 1}, seed=0, scale="smoke", upstream_keys=["y", "x"])
    assert len(k) == 16 and int(k, 16) >= 0
    assert k != trial_key(step="m:f", params={"a": 2, "b": [1, 2]}, seed=0, scale="smoke", upstream_keys=["x", "y"])
    assert k != trial_key(step="m:f", params={"a": 1, "b": [1, 2]}, seed=1, scale="smoke", upstream_keys=["x", "y"])
    assert k != trial_key(step="m:g", params={"a": 1, "b": [1, 2]}, seed=0, scale="smoke", upstream_keys=["x", "y"])
    assert k != trial_key(step="m:f", params={"a": 1, "b": [1, 2]}, seed=0, scale="smoke", upstream_keys=["x", "z"])


def test_spec_hash_tracks_the_plan(tmp_path: Path) -> None:
    a, b = plan_of(tmp_path), plan_of(tmp_path, name="again.yaml")
    assert a.spec_hash == b.spec_hash
    assert plan_of(tmp_path, scale="paper").spec_hash != a.spec_hash
    assert plan_of(tmp_path, STUDY.replace("seeds: [0, 1]", "seeds: [0]"), "s.yaml").spec_hash != a.spec_hash


def test_a_step_modules_scale_fingerprint_is_part_of_the_key(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """Re-sizing a preset keeps its name; the step module's fingerprint of it still changes every key."""
    import grasping.studies
    from ablations.plan import step_scale_fingerprint

    study = """\
    name: fingerprint-test
    scale: cpu
    stages:
      data:
        step: grasping.studies:collect_sim_dataset
        params: {n_human: 10, n_robot: 10}
      proxy:
        step: grasping.studies:train_affordance
        needs: [data]
    """
    step_scale_fingerprint.cache_clear()
    before = {t.stage: t.key for t in plan_of(tmp_path, study)}
    assert before == {t.stage: t.key for t in plan_of(tmp_path, study, name="again.yaml")}
    monkeypatch.setattr(grasping.studies, "scale_fingerprint", lambda scale, step: f"{step} re-sized")
    step_scale_fingerprint.cache_clear()
    try:
        after = {t.stage: t.key for t in plan_of(tmp_path, study, name="resized.yaml")}
    finally:
        step_scale_fingerprint.cache_clear()
    assert after["data"] != before["data"] and after["proxy"] != before["proxy"]
    assert grasping.studies.scale_fingerprint("cpu", "train_affordance") == "train_affordance re-sized"
    k = trial_key(step="m:f", params={}, seed=0, scale="cpu", upstream_keys=[])
    assert k == trial_key(step="m:f", params={}, seed=0, scale="cpu", upstream_keys=[], scale_config=None)
    assert k != trial_key(step="m:f", params={}, seed=0, scale="cpu", upstream_keys=[], scale_config="x")


def test_the_grasping_fingerprint_follows_the_parts_of_the_preset_a_step_reads(monkeypatch) -> None:  # noqa: ANN001
    import dataclasses

    import grasping.presets
    import grasping.studies
    from grasping.studies import scale_fingerprint

    steps = ("collect_sim_dataset", "train_affordance", "train_teacher", "pseudo_label", "train_student",
             "evaluate_in_sim", "some_new_step")  # fmt: skip
    before = {step: scale_fingerprint("cpu", step) for step in steps}
    assert before == {step: scale_fingerprint("cpu", step) for step in steps}
    assert len({scale_fingerprint(s, "train_student") for s in ("smoke", "cpu", "paper")}) == 3
    # Re-size the students only: their fingerprint (and that of a step nobody listed) changes, no other.
    real = grasping.presets.scale

    def resized(name: str):  # noqa: ANN202
        sc = real(name)
        return dataclasses.replace(sc, student_train=dataclasses.replace(sc.student_train, epochs=7))

    monkeypatch.setattr(grasping.studies, "scale_named", resized)
    scale_fingerprint.cache_clear()
    try:
        changed = {step for step in steps if scale_fingerprint("cpu", step) != before[step]}
    finally:
        monkeypatch.undo()
        scale_fingerprint.cache_clear()
    assert changed == {"train_student", "some_new_step"}


def test_exclude_leaves_out_matching_trials_and_what_would_read_them(tmp_path: Path) -> None:
    base = plan_of(tmp_path)
    text = STUDY.replace("    grid: {k: [1, 2, 3]}\n", "    grid: {k: [1, 2, 3]}\n    exclude: [{k: 1, lr: 0.5}, {seed: 1, n: 4}]\n")
    plan = plan_of(tmp_path, text, "exclude.yaml")
    distill = plan.of_stage("distill")
    # 2 n x 2 lr x 3 k x 2 seeds = 24, less (k=1, lr=0.5) in 4 (n, seed) and (seed=1, n=4) in 6 (lr, k), one overlap
    assert len(base.of_stage("distill")) == 24 and len(distill) == 24 - 4 - 6 + 1
    assert not [t for t in distill if t.labels["k"] == 1 and t.labels["lr"] == 0.5]
    assert not [t for t in distill if t.labels["seed"] == 1 and t.labels["n"] == 4]
    # what is kept is the very trial of the full plan; evaluate follows distill
    assert {t.key for t in distill} <= {t.key for t in base.of_stage("distill")}
    assert {t.upstream["distill"] for t in plan.of_stage("evaluate")} == {t.key for t in distill}
    assert len(plan.of_stage("train")) == len(base.of_stage("train"))


def test_a_step_whose_results_changed_meaning_gets_new_keys() -> None:
    """Training since every epoch augments anew (version 2): old runs of those steps are never reused."""
    import grasping.studies
    from grasping.studies import scale_fingerprint

    for step in ("train_affordance", "train_teacher", "train_student", "evaluate_in_sim"):
        assert grasping.studies._STEP_VERSIONS[step] >= 2
        scale_fingerprint.cache_clear()
        with_version = scale_fingerprint("cpu", step)
        saved = dict(grasping.studies._STEP_VERSIONS)
        try:
            del grasping.studies._STEP_VERSIONS[step]
            scale_fingerprint.cache_clear()
            assert scale_fingerprint("cpu", step) != with_version
        finally:
            grasping.studies._STEP_VERSIONS.clear()
            grasping.studies._STEP_VERSIONS.update(saved)
            scale_fingerprint.cache_clear()

"""The trial DAG: lineage-consistent combinations, seeds flowing down, stable content keys."""

from __future__ import annotations

import textwrap
from pathlib import Path

from ablations.plan import build_plan, trial_key
from ablations.spec import load_study

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"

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
    up = plan_of(
        tmp_path, STUDY.replace("    grid: {n: [3, 4]}", "    grid: {n: [3, 4]}\n    params: {offset: 1.0}"), "u.yaml"
    )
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
    from ablations.plan import step_scale_fingerprint

    import grasping.studies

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


def test_a_steps_key_follows_exactly_the_scale_parts_it_declares_reading(monkeypatch) -> None:  # noqa: ANN001
    """Each grasping step's fingerprint changes when a part its ``@reads`` declares changes, and not when
    any other part does; and a step reading a part it did not declare fails instead of running."""
    import dataclasses

    import grasping.presets
    import grasping.studies
    from grasping.step_base import SCALE_PARTS
    from grasping.studies import scale_fingerprint

    steps = {name: fn.scale_parts for name, fn in vars(grasping.studies).items() if hasattr(fn, "scale_parts")}
    assert {"collect_sim_dataset", "train_teacher", "train_student", "evaluate_in_sim", "affordance_maps"} <= set(steps)
    steps["some_new_step"] = frozenset(SCALE_PARTS)  # a step that declares nothing hashes every part
    assert len({scale_fingerprint(s, "train_student") for s in ("smoke", "cpu", "paper")}) == 3
    real = grasping.presets.scale

    def other(part: str):  # noqa: ANN202 - a different value of one part of the cpu scale
        mine = getattr(real("cpu"), part)
        if isinstance(mine, int):
            return mine * 2
        return next(v for v in (getattr(real(n), part) for n in ("paper", "smoke")) if v != mine)

    for part in (p for p in SCALE_PARTS if p != "name"):
        before = {name: scale_fingerprint("cpu", name) for name in steps}
        monkeypatch.setattr(
            grasping.studies, "scale_named", lambda n, part=part: dataclasses.replace(real(n), **{part: other(part)})
        )
        scale_fingerprint.cache_clear()
        try:
            changed = {name for name in steps if scale_fingerprint("cpu", name) != before[name]}
        finally:
            monkeypatch.undo()
            scale_fingerprint.cache_clear()
        assert changed == {name for name, read in steps.items() if part in read}, part


def test_a_step_cannot_read_a_scale_part_it_does_not_declare(tmp_path: Path) -> None:
    import pytest

    from grasping.step_base import begin, reads
    from tests.inline_ctx import InlineContext

    @reads("sim")
    def probe(ctx, part: str):  # noqa: ANN001, ANN202
        return getattr(begin(ctx), part)

    ctx = InlineContext(tmp_path / "probe")
    assert probe(ctx, "sim") is not None and probe(ctx, "name") == ctx.scale
    with pytest.raises(AttributeError, match="probe reads scale part 'augment', which its @reads does not declare"):
        probe(ctx, "augment")
    with pytest.raises(TypeError, match="not parts of a Scale"):
        reads("simulator")


def test_what_a_step_reads_through_its_inputs_their_keys_cover() -> None:
    """A part a step declares reading ``via_inputs`` is hashed by a step upstream of it in every study."""
    from ablations.plan import step_scale_description
    from ablations.spec import import_step

    for path in sorted(EXPERIMENTS.glob("*.yaml")):
        plan = build_plan(load_study(path))
        for trial in plan:
            for part in getattr(import_step(trial.step), "scale_parts_via_inputs", ()):
                ancestors = {plan[k].step for k in trial.lineage.values() if k != trial.key}
                hashed = {
                    s
                    for s in ancestors
                    if any(k.split(".")[0] == part for k, _ in step_scale_description(s, plan.scale))
                }
                assert hashed, (path.name, trial.name, part)


def test_exclude_leaves_out_matching_trials_and_what_would_read_them(tmp_path: Path) -> None:
    base = plan_of(tmp_path)
    text = STUDY.replace(
        "    grid: {k: [1, 2, 3]}\n", "    grid: {k: [1, 2, 3]}\n    exclude: [{k: 1, lr: 0.5}, {seed: 1, n: 4}]\n"
    )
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


RENAMED = """\
name: renamed
stages:
  samples:
    step: tests.toy_steps:make_data
    params: {n: 3}
  fit:
    step: tests.toy_steps:learn
    needs: {data: samples}
    grid: {lr: [0.1, 0.5]}
  refit:
    step: tests.toy_steps:learn
    needs: {data: samples, prior: fit}
    params: {lr: 0.2}
"""


def test_a_study_names_its_stages_and_maps_them_to_a_steps_inputs(tmp_path: Path) -> None:
    """Stage names are the study's own: the step reads ``data`` from a stage called ``samples``, and the
    trial keys are those of the study that names the stage ``data`` (a key hashes what is computed)."""
    plan = plan_of(tmp_path, RENAMED)
    (samples,) = plan.of_stage("samples")
    assert [t.upstream for t in plan.of_stage("fit")] == [{"data": samples.key}] * 2
    fits = {t.key for t in plan.of_stage("fit")}
    assert all(t.upstream["data"] == samples.key and t.upstream["prior"] in fits for t in plan.of_stage("refit"))
    assert plan.study.stages["refit"].needs == ("samples", "fit")
    plain = RENAMED.replace("samples", "data").replace("{data: data}", "[data]")
    assert {t.key for t in plan} == {t.key for t in plan_of(tmp_path, plain, "plain.yaml")}

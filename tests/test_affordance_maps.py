"""The ``affordance_maps`` step at smoke scale: real pybullet scenes and real (untrained) smoke-scale
networks -> ``affordance_maps/maps.npz``, the arrays the report draws; and that adding the step leaves
every other trial key of a study as it was."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from grasping.affordance_maps import MAPS_FILE, ROLE, pick_scenes
from grasping.studies import affordance_maps
from tests.inline_ctx import InlineContext, InlineUpstream


def make_maps_inputs(root: Path) -> dict[str, Path]:
    """A dataset of real pybullet picks with its splits and two untrained smoke nets, laid out as the
    data, teacher and student trials log them (``dataset/``, ``splits.json``, ``model/model.pt``)."""
    from grasping.data import write_dataset
    from grasping.episode import collect_attempts
    from grasping.learning.persist import save_model
    from grasping.nets.rotation import RotationNet
    from grasping.presets import scale

    smoke = scale("smoke")
    attempts = collect_attempts(config=smoke.sim, seed=0, n_attempts=4, labeller="human", scene_prefix="h")
    write_dataset(root / "dataset", attempts, workspace=smoke.sim.workspace, n_angles=smoke.n_angles)
    ids = sorted({a.scene_id for a in attempts})
    (root / "splits.json").write_text(json.dumps({"train": ids[1:], "val": ids[:1], "test": []}))
    for i, role in enumerate(("teacher", "student")):
        torch.manual_seed(i)
        save_model(
            RotationNet.from_config(smoke.grasp_net),
            root / role / "model" / "model.pt",
            meta={"role": role, "scale": "smoke"},
        )
    return {
        "dataset": root / "dataset",
        "splits": root / "splits.json",
        "teacher": root / "teacher" / "model" / "model.pt",
        "student": root / "student" / "model" / "model.pt",
    }


def run_maps_step(root: Path, inputs: dict[str, Path], **params) -> tuple[InlineContext, dict]:
    ctx = InlineContext(
        root / "maps-trial",
        upstreams={
            "data": InlineUpstream("data", {}, {}, inputs["dataset"].parent, name="data[seed=0]"),
            "teacher": InlineUpstream(
                "teacher", {}, {}, inputs["teacher"].parents[1], name="teacher[label_fraction=0.1,seed=0]"
            ),
            "student": InlineUpstream(
                "student", {}, {}, inputs["student"].parents[1], name="student[label_fraction=0.1,seed=0]"
            ),
        },
    )
    return ctx, affordance_maps(ctx, **params)


@pytest.fixture(scope="module")
def smoke_maps(tmp_path_factory) -> tuple[InlineContext, dict, dict[str, Path]]:
    root = tmp_path_factory.mktemp("maps")
    inputs = make_maps_inputs(root)
    ctx, result = run_maps_step(root, inputs)
    return ctx, result, inputs


def test_a_smoke_run_logs_the_maps_of_both_models_on_the_same_scenes(smoke_maps):
    ctx, result, _ = smoke_maps
    path = ctx.artifact_root / MAPS_FILE
    assert path.is_file()
    with np.load(path, allow_pickle=False) as stored:
        arrays = {k: stored[k] for k in stored.files}
    meta = json.loads(str(arrays.pop("meta")))
    assert [m["stage"] for m in meta["models"]] == ["teacher", "student"]
    assert [m["role"] for m in meta["models"]] == ["teacher", "student"]  # from each model file's own meta
    assert meta["models"][0]["name"] == "teacher[label_fraction=0.1,seed=0]" and meta["data"] == "data[seed=0]"
    assert meta["n_angles_deploy"] == 16
    depth = arrays["depth"]
    s, h, w = depth.shape
    assert s == len(meta["scene_ids"]) >= 1 and depth.dtype == np.float32
    for i in (0, 1):
        best, p_max, entropy = arrays[f"model{i}_best"], arrays[f"model{i}_p_max"], arrays[f"model{i}_entropy"]
        assert best.shape == (s, h, w) and p_max.shape == entropy.shape == (s,)
        assert arrays[f"model{i}_strips"].shape == (s, 3, 2, 2)
        assert np.all((best >= 0) & (best <= 1)) and np.allclose(best.reshape(s, -1).max(1), p_max)
        assert np.all(entropy > 0)
    assert not np.array_equal(arrays["model0_best"], arrays["model1_best"])  # two different networks
    assert result["role"] == ROLE and result["models"] == ["teacher", "student"] and result["n_scenes"] == s
    assert result["teacher_map_entropy"] == pytest.approx(float(arrays["model0_entropy"].mean()))
    assert ctx.metrics == [({k: v for k, v in result.items() if k.endswith(("_map_entropy", "_map_p_max"))}, None)]


def test_the_scenes_are_the_human_validation_scenes_where_there_are_enough(smoke_maps):
    from grasping.data import read_dataset

    _, _, inputs = smoke_maps
    table = read_dataset(inputs["dataset"], load_rgb=False)
    val = json.loads(inputs["splits"].read_text())["val"]
    assert [str(table.scene_id[i]) for i in pick_scenes(table, val_scenes=val, count=1)] == val
    # more than the validation split holds: spread over every scene, the first and the last included
    rows = pick_scenes(table, val_scenes=val, count=50)
    assert len(rows) == len(set(table.scene_id)) and rows == sorted(rows)
    assert pick_scenes(table, val_scenes=val, count=0) == []


@pytest.mark.parametrize(
    "params, message",
    [
        ({"scenes": 0}, "scenes=0: must be an integer in [1, 32]"),
        ({"models": []}, "models=[]: must be a non-empty list of stage names"),
    ],
)
def test_bad_params_are_refused_with_the_value(tmp_path, params, message):
    ctx = InlineContext(tmp_path)
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        affordance_maps(ctx, **params)


def test_adding_a_maps_stage_leaves_every_other_trial_key_as_it_was(tmp_path):
    from ablations.plan import build_plan
    from ablations.spec import load_study

    study = Path(__file__).resolve().parents[1] / "experiments" / "quickstart.yaml"
    text = study.read_text()
    assert "grasping.studies:affordance_maps" in text
    without = tmp_path / "quickstart.yaml"
    lines = text.splitlines()
    start = lines.index("  maps:")
    end = next(i for i in range(start + 1, len(lines)) if not lines[i].startswith("    "))
    without.write_text("\n".join(lines[:start] + lines[end:]) + "\n")  # the study as it was before the stage
    with_maps, plain = build_plan(load_study(study)), build_plan(load_study(without))
    assert {t.key for t in with_maps.trials if t.stage != "maps"} == {t.key for t in plain.trials}
    assert len(with_maps.of_stage("maps")) == len(with_maps.of_stage("student")) == 2

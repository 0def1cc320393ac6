"""Named scales and their variants: a variant is its base scale with the cell's fields overridden."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from grasping.nets import RotationNet
from grasping.policy import GraspPolicy
from grasping.presets import SCALES, VARIANTS, base_scale, scale
from grasping.real.cell_config import RealCellConfig
from grasping.sim import SimCell
from grasping.studies import describe_scale, scale_fingerprint

STEPS = ("collect_sim_dataset", "bank_states", "train_affordance", "train_teacher", "train_student")


def test_cpu96_is_the_cpu_preset_with_a_96_px_cell() -> None:
    cpu, cpu96 = scale("cpu"), scale("cpu96")
    assert "cpu96" in SCALES and VARIANTS["cpu96"][0] == "cpu"
    assert cpu96.name == "cpu96" and cpu96.sim.image_px == 96 and cpu.sim.image_px == 64
    assert dataclasses.replace(cpu96.sim, image_px=64) == cpu.sim  # nothing else of the cell moves
    for part in ("grasp_net", "proxy_net", "grasp_train", "student_train", "proxy_train", "augment"):
        assert getattr(cpu96, part) == getattr(cpu, part), part
    assert (cpu96.n_angles, cpu96.n_angles_deploy) == (cpu.n_angles, cpu.n_angles_deploy)
    # the same metres at a finer pixel: the workspace and its margins keep their size in the bin
    assert cpu96.sim.workspace.side_m == cpu.sim.workspace.side_m
    assert cpu96.sim.workspace.margin_m == cpu.sim.workspace.margin_m


@pytest.mark.parametrize("step", STEPS)
def test_a_variants_trials_never_reuse_its_bases(step: str) -> None:
    assert scale_fingerprint("cpu96", step) != scale_fingerprint("cpu", step)
    # not only by name: a step that reads the cell hashes the overridden heightmap, and nothing else moves
    base, variant = describe_scale("cpu", step), describe_scale("cpu96", step)
    assert (variant["sim.image_px"], base["sim.image_px"]) == (96, 64)
    assert {k: v for k, v in variant.items() if k not in ("name", "sim.image_px")} == {
        k: v for k, v in base.items() if k not in ("name", "sim.image_px")
    }


def test_an_unknown_scale_names_the_allowed_ones() -> None:
    with pytest.raises(ValueError, match="scale 'cpu128' is unknown; allowed: smoke, cpu, paper, .*cpu96"):
        scale("cpu128")


def test_a_variant_keeps_its_bases_real_cell() -> None:
    assert base_scale("cpu96") == "cpu" and base_scale("paper") == "paper"
    assert RealCellConfig.preset("cpu96") == RealCellConfig.preset("cpu")
    with pytest.raises(ValueError, match="unknown RealCellConfig preset 'huge'"):
        RealCellConfig.preset("huge")


def test_the_cpu_network_deploys_on_the_96_px_cell() -> None:
    torch.manual_seed(0)
    sc = scale("cpu96")
    with SimCell(sc.sim, seed=3) as cell:
        cell.reset_scene(0)
        obs = cell.observe()
    assert obs.depth_m.shape == (96, 96)
    net = RotationNet.from_config(sc.grasp_net).eval()
    policy = GraspPolicy(
        net, workspace=sc.sim.workspace, n_angles_deploy=sc.n_angles_deploy, n_angles_model=sc.n_angles
    )
    scores = policy.scores(obs.depth_m)
    assert scores.shape == (sc.n_angles_deploy, 96, 96)
    assert np.isfinite(scores).all() and scores.sum() == pytest.approx(1.0, rel=1e-4)
    grasp = policy(obs)
    assert sc.sim.workspace.in_graspable(grasp.row, grasp.col)

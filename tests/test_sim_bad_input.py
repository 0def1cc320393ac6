"""Bad input to the simulated cell: a clear error naming the value and what is allowed, and a usable cell after."""

import numpy as np
import pytest

from grasping.sim import SimCell, SimConfig
from grasping.types import Grasp


@pytest.fixture(scope="module")
def cell():
    with SimCell(SimConfig.preset("smoke"), seed=0) as c:
        yield c


def _still_picks(cell) -> None:
    """The cell renders and a centred grasp across a lone cuboid's narrow side lifts it."""
    w = cell.world
    w.empty_scene()
    body = w.add_block("cuboid", position=(0.0, 0.0, 0.0175))
    w.settle(0.3)
    obs = cell.observe()
    assert obs.depth_m[cell.workspace.metre_to_pixel(0.0, 0.0)] == pytest.approx(0.035, abs=0.002)
    # the cuboid's long side runs along x (rows); at angle 0 the fingers close along y, across its narrow side
    out = cell.pick(cell.grasp_at(0.0, 0.0, 0.0, n_angles=16))
    assert out.success and body not in w.blocks


@pytest.mark.parametrize(
    "grasp, message",
    [
        (
            Grasp(row=float("nan"), col=30, angle_index=0, n_angles=16),
            r"Grasp.row=nan: must be an integer in \[9, 54\]",
        ),
        (
            Grasp(row=30, col=float("inf"), angle_index=0, n_angles=16),
            r"Grasp.col=inf: must be an integer in \[9, 54\]",
        ),
        (Grasp(row=30, col=30, angle_index=1.0, n_angles=16), r"angle_index=1.0: must be an integer in \[0, 15\]"),
        (Grasp(row=30, col=70, angle_index=0, n_angles=16), r"col=70: outside the 64x64 image \[0, 63\]"),
        (Grasp(row=30, col=30, angle_index=0, n_angles=-2), r"n_angles=-2: must be an integer >= 1"),
    ],
)
def test_non_finite_or_out_of_range_grasps_name_the_range(cell, grasp, message):
    with pytest.raises(ValueError, match=message):
        cell.pick(grasp)
    _still_picks(cell)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"block_type": "triangular_prism"}, "block type 'triangular_prism' is unknown; allowed: .*cube"),
        ({"position": (0.0, float("nan"), 0.02)}, r"position y=nan: must be a finite number in \[-0.237, 0.237\]"),
        ({"position": (0.5, 0.0, 0.02)}, r"position x=0.5: must be a finite number in \[-0.237, 0.237\]"),
        ({"position": (0.0, 0.0)}, r"position=\(0.0, 0.0\): must be an \(x, y, z\) tuple"),
        ({"scale": float("inf")}, r"scale=inf: must be a finite number in \[0.2, 5.0\]"),
        ({"yaw": float("nan")}, r"yaw=nan"),
        ({"friction": -1.0}, r"friction=-1.0: must be a finite number in \[0.0, 3.0\]"),
    ],
)
def test_bad_blocks_are_refused_and_nothing_is_added(cell, kwargs, message):
    w = cell.world
    w.empty_scene()
    args = {"block_type": "cube", "position": (0.0, 0.0, 0.02)} | kwargs
    bodies = w.client.getNumBodies()
    with pytest.raises(ValueError, match=message):
        w.add_block(args.pop("block_type"), **args)
    assert w.client.getNumBodies() == bodies and not w.blocks
    _still_picks(cell)


def test_unsatisfiable_scene_configs_name_the_allowed_range(cell):
    with pytest.raises(ValueError, match=r"n_blocks=120: .*cannot fit in the bin.*must be in \[0, 90\]"):
        SimConfig.preset("cpu", n_blocks=120)
    with pytest.raises(ValueError, match=r"n_blocks=40: .*must be in \[0, 11\]"):
        SimConfig.preset("cpu", n_blocks=40, block_unit_m=0.07)
    with pytest.raises(ValueError, match=r"unknown block type 'pyramid'; allowed: .*hex_prism"):
        SimConfig.preset("cpu", block_types=("cube", "pyramid"))
    with pytest.raises(ValueError, match=r"margin_m=0.3: must be a finite number in \[0.0, 0.215\]"):
        SimConfig.preset("cpu", margin_m=0.3)
    with pytest.raises(ValueError, match=r"active_radius_m=0.02: must be a finite number in \[0.0725"):
        SimConfig.preset("cpu", active_radius_m=0.02)
    with pytest.raises(ValueError, match="expected a SimConfig, got dict"):
        SimCell({"image_px": 64})
    with pytest.raises(ValueError, match="scene_index=-3: must be a non-negative integer"):
        cell.world.reset_scene(-3)
    _still_picks(cell)
    # the largest scene the message allows does build, and its blocks stay inside the bin
    with SimCell(SimConfig.preset("smoke", n_blocks=12, block_unit_m=0.07, block_scale=(1.0, 1.0)), seed=0) as big:
        assert len(big.world.blocks) == 12
        for body in big.world.blocks:
            hull = big.world.block_state(body).hull_world()
            assert np.abs(hull[:, :2]).max() < 0.225 + 0.012 + 0.001 and hull[:, 2].min() > -0.001


def test_labellers_refuse_bad_settings(cell):
    from grasping.sim.labellers import HumanLikeOracle

    with pytest.raises(ValueError, match=r"position_noise_m=nan: must be a finite number >= 0"):
        HumanLikeOracle(cell, rng=np.random.default_rng(0), position_noise_m=float("nan"))
    _still_picks(cell)

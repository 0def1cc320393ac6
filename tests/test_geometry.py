"""Pixel <-> metre round trip, the angle grid convention and the Wilson interval."""

import math

import numpy as np
import pytest

from grasping.geometry import AngleGrid, Workspace, closing_axis_px, gripper_yaw
from grasping.stats import wilson_interval


@pytest.mark.parametrize("size_px", [64, 96, 338])
def test_pixel_metre_round_trip(size_px):
    ws = Workspace(size_px=size_px)
    rng = np.random.default_rng(0)
    for row, col in rng.integers(0, size_px, size=(200, 2)):
        x, y = ws.pixel_to_metre(row, col)
        assert ws.x_min_m <= x < ws.x_max_m and ws.y_min_m <= y < ws.y_max_m
        assert ws.metre_to_pixel(float(x), float(y)) == (row, col)


def test_pixel_axes_and_resolution_match_the_paper():
    ws = Workspace(size_px=338)
    assert ws.res_m_per_px == pytest.approx(0.45 / 338)
    # 6 cm margins leave the paper's 248 graspable pixels
    assert ws.size_px - 2 * ws.margin_px == 248
    assert int(ws.graspable_mask().sum()) == 248 * 248
    # row -> x, col -> y
    x0, y0 = ws.pixel_to_metre(0, 0)
    x1, y1 = ws.pixel_to_metre(10, 0)
    assert x1 - x0 == pytest.approx(10 * ws.res_m_per_px) and y1 == pytest.approx(y0)
    # any point of a pixel maps back to that pixel
    res = ws.res_m_per_px
    assert ws.metre_to_pixel(ws.x_min_m + 5.99 * res, ws.y_min_m + 7.01 * res) == (5, 7)


def test_angle_grid_convention():
    grid = AngleGrid(64)
    assert grid.angle(0) == 0.0
    assert grid.angle(16) == pytest.approx(math.pi / 4)
    assert grid.angle(64) == 0.0  # k = n is the same grasp as 0 (the labelling tool could yield it)
    assert grid.index(math.pi) == 0 and grid.index(grid.angle(37)) == 37
    assert grid.rescale_from(3, n_from=16) == 12
    assert grid.subgrid(16) == list(range(0, 64, 4))
    # at phi = 0 the fingers close along the column axis; at pi/2 along the row axis,
    # turning counter-clockwise as displayed (row axis points down, so "up" is -row)
    assert closing_axis_px(0.0) == pytest.approx((0.0, 1.0))
    assert closing_axis_px(math.pi / 2) == pytest.approx((-1.0, 0.0))
    # closing along the column axis is closing along world y
    assert gripper_yaw(0.0) == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match=r"angle_index=64: must be an integer in \[0, 63\]"):
        grid.check(64)


def test_workspace_rejects_bad_values():
    with pytest.raises(ValueError, match="margin_m"):
        Workspace(size_px=64, margin_m=0.3)
    with pytest.raises(ValueError, match="size_px"):
        Workspace(size_px=2)


def test_wilson_interval():
    lo, hi = wilson_interval(60, 100)
    assert lo == pytest.approx(0.5020, abs=1e-3) and hi == pytest.approx(0.6906, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.2 < hi < 0.35
    with pytest.raises(ValueError):
        wilson_interval(5, 3)

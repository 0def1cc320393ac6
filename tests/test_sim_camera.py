"""The simulated camera: a block of known size lands on the right pixels at the right height."""

import numpy as np
import pytest

from grasping.sim import SimCell, SimConfig


@pytest.mark.parametrize("preset", ["smoke", "paper"])
def test_known_block_appears_at_the_right_pixels_and_height(preset):
    cfg = SimConfig.preset(preset)
    with SimCell(cfg, seed=0) as cell:
        w = cell.world
        w.empty_scene()
        # a cube of edge 1.2 * 3.5 cm = 4.2 cm, placed off-centre and off the pixel grid
        x0, y0 = 0.0371, -0.0529
        body = w.add_block("cube", position=(x0, y0, 0.021), scale=1.2)
        edge = cfg.block_unit_m * 1.2
        w.settle(0.5)
        obs = cell.observe()
        ws = obs.workspace
        rows, cols = np.nonzero(obs.depth_m > 0.002)
        # the pixels whose centres lie inside the cube's footprint
        xc, yc = ws.pixel_to_metre(np.arange(ws.size_px), np.arange(ws.size_px))
        exp_rows = np.nonzero(np.abs(xc - x0) < edge / 2)[0]
        exp_cols = np.nonzero(np.abs(yc - y0) < edge / 2)[0]
        assert abs(rows.min() - exp_rows.min()) <= 1 and abs(rows.max() - exp_rows.max()) <= 1
        assert abs(cols.min() - exp_cols.min()) <= 1 and abs(cols.max() - exp_cols.max()) <= 1
        inner = obs.depth_m[exp_rows[1:-1]][:, exp_cols[1:-1]]
        assert np.all(np.abs(inner - edge) < 0.002), (inner.min(), inner.max(), edge)
        # the segmentation agrees with the depth, and the background is the table at 0 m
        assert set(np.unique(obs.info["segmentation"][rows, cols])) == {body}
        assert np.all(obs.depth_m[obs.depth_m <= 0.002] == 0.0)
        assert obs.depth_m.dtype == np.float32 and np.all(np.isfinite(obs.depth_m))
        assert obs.rgb.shape == (ws.size_px, ws.size_px, 3) and obs.rgb.dtype == np.uint8


def test_rows_follow_x_and_cols_follow_y():
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        w = cell.world
        w.empty_scene()
        w.add_block("cube", position=(-0.1, 0.0, 0.0175))
        w.add_block("cube", position=(0.0, 0.1, 0.0175))
        w.settle(0.3)
        obs = cell.observe()
        ws = obs.workspace
        r1, c1 = ws.metre_to_pixel(-0.1, 0.0)
        r2, c2 = ws.metre_to_pixel(0.0, 0.1)
        assert obs.depth_m[r1, c1] > 0.03 and obs.depth_m[r2, c2] > 0.03
        assert obs.depth_m[ws.metre_to_pixel(0.1, 0.0)] == 0.0
        assert obs.depth_m[ws.metre_to_pixel(0.0, -0.1)] == 0.0


def test_render_is_skipped_while_nothing_changed():
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        cell.observe()
        n = cell.counts["renders"]
        a, b = cell.observe(), cell.observe()
        assert cell.counts["renders"] == n
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        a.depth_m[:] = 1.0  # an observation is the caller's copy
        assert cell.observe().depth_m.max() < 1.0

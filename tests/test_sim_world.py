"""Scenes, block shapes, configs and determinism of the simulated world."""

import dataclasses

import numpy as np
import pytest

from grasping.sim import SimCell, SimConfig
from grasping.sim.blocks import BLOCK_TYPES, build_geometry
from grasping.sim.labellers import ExploringPolicy


def test_presets_and_their_errors():
    assert SimConfig.preset("smoke").image_px == 64
    assert SimConfig.preset("cpu").image_px == 64
    paper = SimConfig.preset("paper")
    assert paper.image_px == 338 and paper.n_blocks == 50 and paper.margin_m == 0.06
    assert paper.workspace.size_px - 2 * paper.workspace.margin_px == 248
    assert len(paper.block_types) == 7 and "triangular_prism" not in paper.block_types
    with pytest.raises(ValueError, match="unknown preset 'huge'.*cpu.*paper.*smoke"):
        SimConfig.preset("huge")
    with pytest.raises(ValueError, match="unknown field 'pixels'"):
        SimConfig.preset("smoke", pixels=3)
    with pytest.raises(ValueError, match="unknown block type 'triangle'"):
        SimConfig.preset("smoke", block_types=("cube", "triangle"))
    with pytest.raises(ValueError, match="n_blocks=140: .* cannot fit in the bin"):
        SimConfig.preset("smoke", n_blocks=140)
    with pytest.raises(ValueError, match=r"image_px=4: must be an integer in \[8, 1024\]"):
        SimConfig(image_px=4)
    with pytest.raises(ValueError, match="finger_force_n=nan"):
        SimConfig(finger_force_n=float("nan"))
    with pytest.raises(ValueError, match="block_scale=.*min must not exceed max"):
        SimConfig(block_scale=(1.2, 0.9))
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper.image_px = 10


@pytest.mark.parametrize("block_type", BLOCK_TYPES)
def test_block_geometry_is_consistent(block_type):
    g = build_geometry(block_type, unit_m=0.035, scale=1.0)
    size = np.array(g.size_m)
    lo, hi = g.mesh_vertices.min(axis=0), g.mesh_vertices.max(axis=0)
    np.testing.assert_allclose(hi - lo, size, atol=1e-6)
    np.testing.assert_allclose(g.hull_points.max(axis=0) - g.hull_points.min(axis=0), size, atol=1e-6)
    assert 0 < g.volume_m3 <= np.prod(size) + 1e-12
    assert np.all(np.abs(g.com) <= size / 2)
    assert g.mesh_triangles.max() < len(g.mesh_vertices)
    with pytest.raises(ValueError, match="unknown"):
        build_geometry("pyramid", unit_m=0.035, scale=1.0)


@pytest.mark.parametrize("preset", ["smoke", "cpu"])
def test_scene_has_the_configured_blocks_at_rest_in_the_bin(preset):
    cfg = SimConfig.preset(preset)
    with SimCell(cfg, seed=4) as cell:
        w = cell.world
        assert len(w.blocks) == cfg.n_blocks == (50 if preset == "cpu" else 12)
        assert w.max_block_speed() < cfg.settle_speed_m_s
        types = {b.geometry.block_type for b in w.blocks.values()}
        assert types <= set(BLOCK_TYPES) and (preset == "smoke" or types == set(BLOCK_TYPES))
        half = cfg.workspace_m / 2 + 0.012 + 0.001  # the bin's inner walls
        hulls = [w.block_state(body).hull_world() for body in w.blocks]
        for hull in hulls:
            assert np.abs(hull[:, :2]).max() <= half and hull[:, 2].min() > -0.002
        # 50 blocks make a pile, not a layer: some rest on others
        assert preset == "smoke" or sum(h[:, 2].min() > 0.01 for h in hulls) >= 3
        # at rest means at rest: woken and left alone for a while, the pile hardly moves
        before = np.array([w.block_state(b).position for b in w.blocks])
        w.set_sleeping(False)
        w.step(60)
        after = np.array([w.block_state(b).position for b in w.blocks])
        assert np.median(np.linalg.norm(after - before, axis=1)) < 0.001
        cell.reset_scene()
        masses = [b.mass_kg for b in w.blocks.values()]
        frictions = [b.friction for b in w.blocks.values()]
        assert len(set(np.round(masses, 6))) > 1 and len(set(np.round(frictions, 6))) > 1
        scene0 = cell.observe().depth_m
        cell.reset_scene()
        assert w.scene_index == 2 and not np.array_equal(scene0, cell.observe().depth_m)


def _run(cell, policy, n):
    out = []
    for _ in range(n):
        obs = cell.observe()
        o = cell.pick(policy(obs))
        out.append((obs.depth_m.copy(), o.success, o.info["steps"]))
    return out


def test_same_seed_same_scenes_and_outcomes_even_with_two_worlds_in_one_process():
    cfg = SimConfig.preset("smoke")
    with SimCell(cfg, seed=11) as a, SimCell(cfg, seed=11) as b, SimCell(cfg, seed=12) as c:
        pa = ExploringPolicy(a, rng=np.random.default_rng(5))
        pb = ExploringPolicy(b, rng=np.random.default_rng(5))
        # interleaved: a world shares nothing with another in the same process
        ra, rb = [], []
        for _ in range(4):
            ra += _run(a, pa, 1)
            rb += _run(b, pb, 1)
        for (da, sa, na), (db, sb, nb) in zip(ra, rb):
            np.testing.assert_array_equal(da, db)
            assert (sa, na) == (sb, nb)
        assert not np.array_equal(c.observe().depth_m, ra[0][0])
        a.reset_scene()
        b.reset_scene()
        np.testing.assert_array_equal(a.observe().depth_m, b.observe().depth_m)


def test_freezing_far_blocks_is_undone_exactly():
    with SimCell(SimConfig.preset("smoke"), seed=2) as cell:
        w = cell.world
        before = {b: w.client.getDynamicsInfo(b, -1)[:3] for b in w.blocks}
        n = w.freeze_outside(0.0, 0.0, 0.08)
        assert 0 < n < len(w.blocks)
        assert any(w.client.getDynamicsInfo(b, -1)[0] == 0.0 for b in w.blocks)
        w.release()
        after = {b: w.client.getDynamicsInfo(b, -1)[:3] for b in w.blocks}
        for b in before:
            np.testing.assert_allclose(before[b][0], after[b][0])
            np.testing.assert_allclose(before[b][2], after[b][2], rtol=1e-6)

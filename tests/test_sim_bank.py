"""The bank of bin states: collected along labeller episodes, written once, rebuilt exactly anywhere."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from grasping.sim import SimCell, SimConfig
from grasping.sim.bank import BankError, collect_episode, number_states, read_bank, sim_fingerprint, write_bank
from tests.conftest import REPO_ROOT, worker_env

SMOKE = SimConfig.preset("smoke")

# Rebuilds one state in a fresh interpreter and picks once at the bin's highest graspable pixel.
REBUILD = """
import json, sys
import numpy as np
from grasping.sim import SimCell, SimConfig
from grasping.sim.bank import read_bank
bank = read_bank(sys.argv[1]); state = bank.states[int(sys.argv[2])]
with SimCell(SimConfig.preset("smoke"), seed=123) as cell:
    cell.reset_scene(); cell.restore(state.blocks, scene_index=state.index)
    depth = cell.observe().depth_m
    np.save(sys.argv[3], depth)
    masked = np.where(cell.workspace.graspable_mask(), depth, -1.0)
    r, c = np.unravel_index(int(np.argmax(masked)), depth.shape)
    from grasping.types import Grasp
    out = cell.pick(Grasp(row=int(r), col=int(c), angle_index=3, n_angles=16))
    print(json.dumps({"success": out.success, "pose": out.pose, "blocks": len(cell.world.blocks)}))
"""


@pytest.fixture(scope="module")
def bank_file(tmp_path_factory) -> Path:
    episodes = [collect_episode(config=SMOKE, seed=5, episode=e, stride=2) for e in range(2)]
    states = number_states(episodes, 8)
    return write_bank(tmp_path_factory.mktemp("bank") / "bank.parquet", states, config=SMOKE, seed=5, labeller="human")


def _pick_here(bank_file: Path, index: int, tmp: Path) -> tuple[np.ndarray, dict]:
    from grasping.types import Grasp

    state = read_bank(bank_file).states[index]
    with SimCell(SMOKE, seed=0) as cell:
        cell.restore(state.blocks, scene_index=state.index)
        depth = cell.observe().depth_m
        masked = np.where(cell.workspace.graspable_mask(), depth, -1.0)
        r, c = np.unravel_index(int(np.argmax(masked)), depth.shape)
        out = cell.pick(Grasp(row=int(r), col=int(c), angle_index=3, n_angles=16))
        return depth, {"success": out.success, "pose": list(out.pose), "blocks": len(cell.world.blocks)}


def test_bank_holds_full_and_half_cleared_bins_and_round_trips(bank_file):
    bank = read_bank(bank_file)
    assert len(bank) == 8 and [s.index for s in bank.states] == list(range(8))
    assert bank.sim_fingerprint == sim_fingerprint(SMOKE) != sim_fingerprint(SimConfig.preset("cpu"))
    picks = [s.pick for s in bank.states]
    assert 0 in picks and max(picks) > 0, picks  # full bins and bins the labeller had begun to clear
    sizes = [len(s.blocks) for s in bank.states]
    assert max(sizes) == SMOKE.n_blocks and min(sizes) < SMOKE.n_blocks
    again = write_bank(bank_file.parent / "copy.parquet", bank.states, config=SMOKE, seed=5, labeller="human")
    assert read_bank(again).states == bank.states  # exact: every float round-trips


def test_a_state_rebuilt_in_another_process_looks_and_picks_the_same(bank_file, tmp_path):
    for index in (0, 5):
        depth, here = _pick_here(bank_file, index, tmp_path)
        out = subprocess.run(
            [sys.executable, "-c", REBUILD, str(bank_file), str(index), str(tmp_path / "d.npy")],
            capture_output=True,
            text=True,
            cwd=REPO_ROOT,
            env=worker_env(),
            check=True,
        )
        there = json.loads(out.stdout.strip().splitlines()[-1])
        np.testing.assert_array_equal(np.load(tmp_path / "d.npy"), depth)  # the same heightmap, bit for bit
        assert there == here, (index, there, here)  # the same pick outcome, pose and blocks left


def test_the_rebuilt_state_is_the_captured_one(tmp_path):
    with SimCell(SMOKE, seed=11) as cell:
        captured = cell.world.capture()
        depth = cell.observe().depth_m
        cell.reset_scene()
        cell.restore(captured)
        np.testing.assert_array_equal(cell.observe().depth_m, depth)


def _rewrite(src: Path, dest: Path, *, state: int, column: str, value: float) -> Path:
    table = pq.read_table(src)
    rows = table.column("state").to_pylist()
    col = table.column(column).to_pylist()
    col[rows.index(state)] = value
    import pyarrow as pa

    changed = table.set_column(table.schema.get_field_index(column), column, pa.array(col))
    pq.write_table(changed.replace_schema_metadata(table.schema.metadata), dest)
    return dest


def test_a_corrupt_bank_is_refused_naming_file_and_state(bank_file, tmp_path):
    moved = _rewrite(bank_file, tmp_path / "moved.parquet", state=3, column="px", value=0.01234)
    with pytest.raises(BankError, match=r"moved\.parquet: state 3 does not match its digest"):
        read_bank(moved)
    broken = _rewrite(bank_file, tmp_path / "nan.parquet", state=6, column="qw", value=float("nan"))
    with pytest.raises(BankError, match=r"nan\.parquet: state 6: .*non-finite"):
        read_bank(broken)
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(bank_file.read_bytes()[:300])
    with pytest.raises(BankError, match=r"cut\.parquet: not a readable Parquet file"):
        read_bank(cut)
    with pytest.raises(BankError, match="no such|not a readable"):
        read_bank(tmp_path / "missing.parquet")

"""The one pick loop (``pick_epoch``) with what differs passed in, and the one empty-scene guard."""

import pytest

from grasping.episode import check_scenes_come_full, pick_epoch
from grasping.sim import SimCell, SimConfig
from tests.test_episode import _far_corner_policy  # picks where no block is: fails every time


def test_a_resumed_epoch_counts_its_failures_and_a_stop_leaves_the_scene():
    with SimCell(SimConfig.preset("smoke"), seed=0) as cell:
        w = cell.world
        w.empty_scene()
        w.add_block("plank", position=(0.05, 0.05, 0.01), scale=1.25)  # far from the corner it picks at
        w.settle(0.3)
        scene = w.scene_index
        asked = []

        def stop(made: int) -> str | None:
            asked.append(made)
            return "paused" if made == 2 else None

        run = pick_epoch(cell, _far_corner_policy, stop=stop)
        assert (run.end, len(run.outcomes), asked) == ("paused", 2, [0, 1, 2])
        # three failures already in a row: two more end the epoch, and the loop never resets a scene
        run = pick_epoch(cell, _far_corner_policy, failures=3)
        assert (run.end, len(run.outcomes)) == ("failures", 2)
        assert w.scene_index == scene and not any(o.success for o in run.outcomes)
        w.empty_scene()
        assert pick_epoch(cell, _far_corner_policy).end == "empty"
        with pytest.raises(ValueError, match="pick_epoch max_consecutive_failures=0"):
            pick_epoch(cell, _far_corner_policy, max_consecutive_failures=0)


def test_three_empty_scenes_in_a_row_stop_a_loop_with_its_hint():
    check_scenes_come_full([("empty", 0), ("empty", 0)], who="x", hint="h")  # two are not yet three
    check_scenes_come_full([("empty", 0), ("empty", 3), ("empty", 0), ("fault", 0)], who="x", hint="h")
    with pytest.raises(RuntimeError, match="evaluate_on_cell: 3 scenes in a row were empty after a reset; check it"):
        check_scenes_come_full([("failures", 4), *[("empty", 0)] * 3], who="evaluate_on_cell", hint="check it")

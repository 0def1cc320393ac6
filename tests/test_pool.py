"""Evaluation pools on the real Ray: ids, per-actor environment, a killed actor, stats, and ctx.map."""

from __future__ import annotations

import os
import signal
import threading
import uuid
from pathlib import Path

import pytest
from ablations.pool import PoolConfig, PoolError, run_pool
from ablations.spec import load_study
from ablations.sweep import run_sweep
from mlflow import MlflowClient
from rich.console import Console

from tests.toy_steps import KillableItem, fails_on, pool_item, wait_for

pytestmark = pytest.mark.usefixtures("ray_session")


def _lines(path: Path) -> list[str]:
    return path.read_text().split() if path.exists() else []


def test_pool_runs_items_by_id_in_their_own_environment(tmp_path: Path) -> None:
    items = {"a": 1, "b": 2, "c": 3, "d": 4, "e": 5}
    config = PoolConfig(num_workers=2, num_cpus=1, env_vars={"TOY_POOL_ENV": "pool-env"})
    out = run_pool(KillableItem(str(tmp_path), victim=-1), items, config=config)
    assert list(out.results) == list(items)  # ids kept, in the items' order
    assert [r["square"] for r in out.ordered()] == [1, 4, 9, 16, 25]
    assert {r["env"] for r in out.ordered()} == {"pool-env"}
    assert len({r["pid"] for r in out.ordered()}) == 2 and os.getpid() not in {r["pid"] for r in out.ordered()}
    st = out.stats
    assert (st.items, st.workers, st.restarts, st.requeued, st.duplicates_dropped) == (5, 2, 0, 0, 0)
    assert st.wall_s > 0 and st.items_per_s > 0 and 0 < st.utilisation <= 1
    assert set(st.metrics()) >= {"pool_items_per_s", "pool_utilisation", "pool_restarts"}
    assert sorted(_lines(tmp_path / "completions.txt")) == sorted(str(v) for v in items.values())


def test_killed_actor_items_are_redone_elsewhere_and_counted_once(tmp_path: Path) -> None:
    victim = 2

    def kill_victim() -> None:
        pid_file = tmp_path / "victim.pid"
        wait_for(pid_file, timeout_s=120)
        os.kill(int(pid_file.read_text()), signal.SIGKILL)

    killer = threading.Thread(target=kill_victim, daemon=True)
    killer.start()
    told: list[tuple[int, int]] = []
    out = run_pool(
        KillableItem(str(tmp_path), victim=victim),
        list(range(6)),
        config=PoolConfig(num_workers=2),
        on_result=lambda item, result: told.append((item, result["square"])),
    )
    killer.join(timeout=5)
    killed = int((tmp_path / "victim.pid").read_text())

    assert [r["square"] for r in out.ordered()] == [x * x for x in range(6)]
    assert out.stats.restarts == 1 and out.stats.requeued == 1 and out.stats.duplicates_dropped == 0
    assert out.stats.items == 6
    # Each item's result was told as it arrived, once, the lost attempt not at all: a step's progress count.
    assert sorted(told) == [(x, x * x) for x in range(6)]
    # The victim's item was attempted twice (the second time on another process), completed once.
    attempts = [line.split() for line in (tmp_path / "attempts.txt").read_text().splitlines()]
    victim_pids = [int(pid) for x, pid, _ in attempts if int(x) == victim]
    assert len(victim_pids) == 2 and victim_pids[0] == killed and victim_pids[1] != killed
    assert out.results[victim]["pid"] == victim_pids[1]
    assert sorted(int(x) for x in _lines(tmp_path / "completions.txt")) == list(range(6))
    # The replacement actor has a new worker index (three actors were created in all).
    assert {w for _, _, w in attempts} == {"0", "1", "2"}


def test_a_work_function_error_is_raised_naming_the_item() -> None:
    with pytest.raises(KeyError, match="item 3 is bad") as info:
        run_pool(fails_on, list(range(5)), config=PoolConfig(num_workers=2))
    assert any("pool item 3" in note for note in getattr(info.value, "__notes__", []))


def test_a_pool_no_node_can_host_is_refused() -> None:
    with pytest.raises(PoolError, match="no Ray node has that"):
        run_pool(pool_item, [1, 2], config=PoolConfig(num_workers=2, resources={"no_such_thing": 1}))
    with pytest.raises(ValueError, match="num_workers=0"):
        PoolConfig(num_workers=0)


POOLED = """\
name: {name}
stages:
  eval:
    step: tests.toy_steps:pooled_eval
    params: {{n: 6, num_workers: 2, salt: {salt}}}
    resources: {{cpus: 2}}
"""


def test_ctx_map_in_a_trial_uses_the_pool_and_logs_its_stats(tmp_path: Path, mlflow_server: str) -> None:
    salt = uuid.uuid4().hex[:8]
    study_file = tmp_path / "pooled.yaml"
    study_file.write_text(POOLED.format(name=f"toy-pool-{salt}", salt=salt))
    out = run_sweep(
        load_study(study_file), tracking_uri=mlflow_server, runs_root=tmp_path / "runs", console=Console(width=160)
    )
    assert out.exit_code == 0
    (rec,) = out.records
    assert rec.result["values"] == [x * x for x in range(6)]
    assert len(rec.result["pids"]) == 2  # two actors, two processes
    metrics = MlflowClient(mlflow_server).get_run(rec.run_id).data.metrics
    assert metrics["pool_items"] == 6 and metrics["pool_workers"] == 2 and metrics["pool_restarts"] == 0
    assert metrics["pool_items_per_s"] > 0 and 0 < metrics["pool_utilisation"] <= 1

"""Throughput of the simulated cell: picks per second per process, at the cpu and paper resolutions.

Each worker is a fresh process (spawned, so its memory is its own) that runs epochs with the human-like
oracle and times only the simulator: ``observe`` (render), ``pick`` (physics) and ``reset_scene`` (new
scene, drop and settle); the policy's own time is excluded. Scene resets are included, amortised over
the epochs as they happen. One and two workers run in the same invocation (the two start together at a
barrier), so the scaling ratio is measured under the same machine load. On a shared machine that ratio
mostly measures the other tenants: the picks per CPU second (``*_per_cpu_s``) are printed beside the
wall-clock figures to tell the simulator's own cost from the load (``uptime`` is printed before and
after). The last line printed is one JSON object.

    python benchmarks/sim_throughput.py [--picks 150] [--paper-picks 80] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import subprocess
import time


class _Stopwatch:
    """Wall and CPU seconds spent inside the calls it times."""

    def __init__(self) -> None:
        self.wall_s = self.cpu_s = 0.0

    def timed(self, fn, *args):  # noqa: ANN001, ANN002, ANN202
        t, c = time.perf_counter(), time.process_time()
        try:
            return fn(*args)
        finally:
            self.wall_s += time.perf_counter() - t
            self.cpu_s += time.process_time() - c


class _TimedCell:
    """A cell whose simulator calls the stopwatch times, so that the shared pick loop runs it and the
    policy's own time stays out of the figures."""

    def __init__(self, cell: object, watch: _Stopwatch) -> None:
        self.cell, self.watch = cell, watch

    def observe(self):  # noqa: ANN201
        return self.watch.timed(self.cell.observe)

    def pick(self, grasp):  # noqa: ANN001, ANN201
        return self.watch.timed(self.cell.pick, grasp)


def worker(preset: str, n_picks: int, seed: int, barrier: object, results: object) -> None:
    """One process: build a cell and pick ``n_picks`` times, timing the simulator only (wall and CPU)."""
    import numpy as np

    from grasping.episode import pick_epoch
    from grasping.sim import SimCell, SimConfig
    from grasping.sim.labellers import HumanLikeOracle

    cfg = SimConfig.preset(preset)
    successes = picks = 0

    barrier.wait()  # the processes of one run start their timed work together
    t0 = time.perf_counter()
    watch = _Stopwatch()
    cell = watch.timed(lambda: SimCell(cfg, seed=seed).open())  # the first scene counts like any reset
    timed = _TimedCell(cell, watch)
    oracle = HumanLikeOracle(cell, rng=np.random.default_rng(seed))
    while picks < n_picks:
        # the one pick loop of sim and real (empty bin or five failures in a row end an epoch)
        left = n_picks - picks
        epoch = pick_epoch(timed, oracle, stop=lambda made, left=left: "budget" if made >= left else None)
        picks += len(epoch.outcomes)
        successes += sum(o.success for o in epoch.outcomes)
        if epoch.end != "budget":
            watch.timed(cell.reset_scene)
    sim_s, sim_cpu_s = watch.wall_s, watch.cpu_s
    timings, counts = dict(cell.timings), dict(cell.counts)
    cell.close()
    results.put(
        {
            "preset": preset,
            "picks": picks,
            "successes": successes,
            "sim_s": sim_s,
            "sim_cpu_s": sim_cpu_s,
            "wall_s": time.perf_counter() - t0,
            "picks_per_s": picks / sim_s,
            "picks_per_cpu_s": picks / sim_cpu_s,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "timings_s": timings,
            "counts": counts,
        }
    )


def run(preset: str, n_picks: int, n_procs: int, seed: int) -> list[dict]:
    """``n_procs`` fresh processes (spawned: each one's memory is its own), one worker each, at once."""
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(n_procs), ctx.Queue()
    procs = [
        ctx.Process(target=worker, args=(preset, n_picks, seed + 1000 * i, barrier, results)) for i in range(n_procs)
    ]
    for p in procs:
        p.start()
    out = [results.get() for _ in procs]
    for p in procs:
        p.join()
        if p.exitcode:
            raise RuntimeError(f"sim_throughput: a {preset} worker exited with code {p.exitcode}")
    return sorted(out, key=lambda r: r["wall_s"])


def per_step_ms(results: list[dict]) -> dict[str, float]:
    """Milliseconds per physics step in each stepped phase: where solver iterations and awake blocks cost."""
    out = {}
    for phase in ("descend", "close", "lift", "hold", "settle", "reset"):
        t = sum(r["timings_s"].get(phase, 0.0) for r in results)
        n = sum(r["counts"].get(f"{phase}_steps", 0) for r in results)
        if n:
            out[phase] = round(1e3 * t / n, 3)
    return out


def render_ms(r: dict) -> float:
    return round(1e3 * r["timings_s"].get("render", 0.0) / max(1, r["counts"].get("renders", 0)), 2)


def success_rate(results: list[dict]) -> float:
    return round(sum(r["successes"] for r in results) / sum(r["picks"] for r in results), 3)


def breakdown(results: list[dict]) -> dict[str, float]:
    """Share of the simulator's time per phase, over all workers."""
    total: dict[str, float] = {}
    for r in results:
        for k, v in r["timings_s"].items():
            total[k] = total.get(k, 0.0) + v
    sim = sum(r["sim_s"] for r in results)
    shares = {k: round(v / sim, 3) for k, v in sorted(total.items(), key=lambda kv: -kv[1])}
    shares["other"] = round(1 - sum(total.values()) / sim, 3)
    return shares


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--picks", type=int, default=150, help="picks per worker at the cpu resolution")
    ap.add_argument("--paper-picks", type=int, default=80, help="picks per worker at the paper resolution")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    load_before = os.getloadavg()[0]
    print("uptime before:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    cpu1 = run("cpu", args.picks, 1, args.seed)
    cpu2 = run("cpu", args.picks, 2, args.seed)
    paper1 = run("paper", args.paper_picks, 1, args.seed)
    paper2 = run("paper", args.paper_picks, 2, args.seed)
    for name, res in (("cpu x1", cpu1), ("cpu x2", cpu2), ("paper x1", paper1), ("paper x2", paper2)):
        for r in res:
            print(
                f"{name}: {r['picks']} picks, {r['picks_per_s']:.2f} picks/s, {r['picks_per_cpu_s']:.2f} per CPU s "
                f"(sim {r['sim_s']:.1f} s, wall "
                f"{r['wall_s']:.1f} s), success {r['successes'] / r['picks']:.2f}, rss {r['peak_rss_mb']:.0f} MB"
            )
    cpu_1 = cpu1[0]["picks_per_s"]
    cpu_2 = sum(r["picks_per_s"] for r in cpu2)
    cpu_1_cpu = cpu1[0]["picks_per_cpu_s"]
    cpu_2_cpu = sum(r["picks_per_cpu_s"] for r in cpu2)
    paper_1 = paper1[0]["picks_per_s"]
    paper_2 = sum(r["picks_per_s"] for r in paper2)
    rss = max(r["peak_rss_mb"] for r in cpu1 + cpu2 + paper1 + paper2)
    result = {
        "cpu_picks_per_s_1proc": round(cpu_1, 2),
        "cpu_picks_per_s_2proc": round(cpu_2, 2),
        "cpu_scaling_2proc": round(cpu_2 / cpu_1, 2),
        "paper_picks_per_s_1proc": round(paper_1, 2),
        "paper_picks_per_s_2proc": round(paper_2, 2),
        "paper_scaling_2proc": round(paper_2 / paper_1, 2),
        "peak_rss_mb": round(rss, 1),
        "success_rate_oracle_cpu": success_rate(cpu1 + cpu2),
        "success_rate_oracle_paper": success_rate(paper1 + paper2),
        "time_share_cpu": breakdown(cpu1 + cpu2),
        "time_share_paper": breakdown(paper1 + paper2),
        "cpu_picks_per_cpu_s_1proc": round(cpu_1_cpu, 2),
        "cpu_picks_per_cpu_s_2proc": round(cpu_2_cpu, 2),
        "steps_per_pick_cpu": round(sum(r["counts"].get("pick_steps", 0) for r in cpu1) / cpu1[0]["picks"], 1),
        "steps_per_reset_cpu": round(
            sum(r["counts"].get("reset_steps", 0) for r in cpu1)
            / max(1, sum(r["counts"].get("resets", 0) for r in cpu1)),
            1,
        ),
        "frozen_blocks_per_pick_cpu": round(
            sum(r["counts"].get("frozen_blocks", 0) for r in cpu1) / cpu1[0]["picks"], 1
        ),
        "ms_per_step_cpu": per_step_ms(cpu1),
        "render_ms_cpu": render_ms(cpu1[0]),
        "render_ms_paper": render_ms(paper1[0]),
        "targets_met": {
            "cpu_ge_4_per_proc": cpu_1 >= 4.0,
            "paper_ge_1_5_per_proc": paper_1 >= 1.5,
            "scaling_ge_1_7": cpu_2 / cpu_1 >= 1.7,
            "rss_lt_300mb": rss < 300,
        },
        "load_avg_1min_before": round(load_before, 2),
        "load_avg_1min_after": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
    }
    print("uptime after:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    print(json.dumps(result))


if __name__ == "__main__":
    main()

"""Throughput of the simulated cell: picks per second per process, at the cpu and paper resolutions.

Each worker is a fresh process (spawned, so its memory is its own) that runs epochs with the human-like
oracle and times only the simulator: ``observe`` (render), ``pick`` (physics) and ``reset_scene`` (new
scene, drop and settle); the policy's own time is excluded. Scene resets are included, amortised over
the epochs as they happen. One and two workers run in the same invocation, so the scaling ratio is
measured under the same machine load. The last line printed is one JSON object.

    python benchmarks/sim_throughput.py [--picks 150] [--paper-picks 80] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import time


def worker(preset: str, n_picks: int, seed: int) -> dict:
    import numpy as np

    from grasping.episode import is_empty
    from grasping.sim import SimCell, SimConfig
    from grasping.sim.labellers import HumanLikeOracle

    cfg = SimConfig.preset(preset)
    sim_s = 0.0
    successes = 0
    t0 = time.perf_counter()
    with SimCell(cfg, seed=seed) as cell:
        sim_s += time.perf_counter() - t0  # the first scene
        oracle = HumanLikeOracle(cell, rng=np.random.default_rng(seed))
        picks = failures = 0
        while picks < n_picks:
            t = time.perf_counter()
            obs = cell.observe()
            sim_s += time.perf_counter() - t
            if is_empty(obs) or failures >= 5:
                t = time.perf_counter()
                cell.reset_scene()
                sim_s += time.perf_counter() - t
                failures = 0
                continue
            grasp = oracle(obs)
            t = time.perf_counter()
            outcome = cell.pick(grasp)
            sim_s += time.perf_counter() - t
            picks += 1
            successes += outcome.success
            failures = 0 if outcome.success else failures + 1
        timings = dict(cell.timings)
        counts = dict(cell.counts)
    return {
        "preset": preset,
        "picks": picks,
        "successes": successes,
        "sim_s": sim_s,
        "wall_s": time.perf_counter() - t0,
        "picks_per_s": picks / sim_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "timings_s": timings,
        "counts": counts,
    }


def run(preset: str, n_picks: int, n_procs: int, seed: int) -> list[dict]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(n_procs) as pool:
        return pool.starmap(worker, [(preset, n_picks, seed + 1000 * i) for i in range(n_procs)])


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
    cpu1 = run("cpu", args.picks, 1, args.seed)
    cpu2 = run("cpu", args.picks, 2, args.seed)
    paper1 = run("paper", args.paper_picks, 1, args.seed)
    paper2 = run("paper", args.paper_picks, 2, args.seed)
    for name, res in (("cpu x1", cpu1), ("cpu x2", cpu2), ("paper x1", paper1), ("paper x2", paper2)):
        for r in res:
            print(f"{name}: {r['picks']} picks, {r['picks_per_s']:.2f} picks/s (sim {r['sim_s']:.1f} s, wall "
                  f"{r['wall_s']:.1f} s), success {r['successes'] / r['picks']:.2f}, rss {r['peak_rss_mb']:.0f} MB")
    cpu_1 = cpu1[0]["picks_per_s"]
    cpu_2 = sum(r["picks_per_s"] for r in cpu2)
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
        "success_rate_oracle_cpu": round(sum(r["successes"] for r in cpu1 + cpu2) / sum(r["picks"] for r in cpu1 + cpu2), 3),
        "success_rate_oracle_paper": round(
            sum(r["successes"] for r in paper1 + paper2) / sum(r["picks"] for r in paper1 + paper2), 3),
        "time_share_cpu": breakdown(cpu1 + cpu2),
        "time_share_paper": breakdown(paper1 + paper2),
        "steps_per_pick_cpu": round(sum(r["counts"].get("pick_steps", 0) for r in cpu1) / cpu1[0]["picks"], 1),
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
    print(json.dumps(result))


if __name__ == "__main__":
    main()

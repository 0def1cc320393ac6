"""Throughput of the simulated evaluation: picks per second on one and two pool actors, where a pick's
time goes (policy vs simulator), and the deployment policy's cost at paper scale, wrapper vs loop.

One invocation runs everything, so every ratio compares runs under the same machine load: the cpu
preset's episodes (the paper's protocol, one model) on a pool of 1 actor, then of 2 actors (each actor
a fresh Ray actor process with one CPU and one torch thread); then, in this process with one thread,
the paper preset's network scoring one 338 px scene's 16 angles in one backbone call, in chunks of
8, 4, 2 and 1 angles per call, and as the released code's per-angle loop. ``paper_ms_wrapper`` is the
chunk ``grasping.policy.deploy_chunk`` picks for a CPU at that resolution (the one evaluations use).

Per-pick CPU figures (``picks_per_cpu_s_*``: each actor's picks per CPU second of its own process,
summed over the actors) hold on a loaded machine where wall-clock ones do not. The last line printed
is one JSON object.

    python benchmarks/sim_eval_throughput.py [--picks 150] [--model PATH] [--paper-repeats 1] [--skip-paper]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def model_file(path: str | None, tmp: Path) -> bytes:
    """The model to judge: a trained model file, or an untrained cpu-preset network."""
    if path:
        return Path(path).read_bytes()
    from grasping.learning.config import NetConfig
    from grasping.learning.persist import save_model
    from grasping.nets import RotationNet

    torch.manual_seed(0)
    net = RotationNet.from_config(NetConfig.preset("cpu", role="grasp"))
    return save_model(net, tmp / "model.pt", meta={"role": "teacher", "scale": "cpu"}).read_bytes()


def pool_run(setup, picks: int, actors: int) -> dict:  # noqa: ANN001
    from ablations.pool import PoolConfig, run_pool

    from grasping.sim_eval import costs, run_episodes

    stats = []

    def map_fn(fn, items, num_workers=None):  # noqa: ANN001, ANN202
        out = run_pool(fn, list(items), config=PoolConfig(num_workers=actors, env_vars={"OMP_NUM_THREADS": "1"}))
        stats.append(out.stats)
        return out.ordered()

    t0 = time.perf_counter()
    by_model, _, jobs = run_episodes(setup=setup, picks=picks, map_fn=map_fn, num_workers=actors)
    wall = time.perf_counter() - t0
    n = sum(len(rows) for rows in by_model.values())
    done = sum(len(j.records) for j in jobs)  # every pick an actor made, kept or past the N
    per_pid: dict[int, list] = {}
    for j in jobs:
        per_pid.setdefault(j.pid, []).append(j)
    per_cpu = sum(sum(len(j.records) for j in js) / max(1e-9, sum(j.cpu_s for j in js)) for js in per_pid.values())
    spent = costs(jobs)
    log(
        f"  {actors} actor(s): {done} picks in {wall:.1f} s ({done / wall:.2f}/s), {per_cpu:.2f} per CPU s, "
        f"policy {spent['ms_per_pick_policy']:.0f} ms, sim {spent['ms_per_pick_sim']:.0f} ms per pick, "
        f"success {np.mean([r.success for rows in by_model.values() for r in rows]):.2f}"
    )
    return {
        "picks": n,
        "done": done,
        "wall_s": wall,
        "picks_per_s": done / wall,
        "picks_per_cpu_s": per_cpu,
        "policy_share": spent["policy_share"],
        "rss": max(j.peak_rss_mb for j in jobs),
        "pss": max(j.pss_mb for j in jobs),
        "waves": len(stats),
        "ms_policy": spent["ms_per_pick_policy"],
        "ms_sim": spent["ms_per_pick_sim"],
    }


def paper_policy_ms(repeats: int) -> dict:
    """One 338 px scene, 16 deployed angles, paper network, one thread: ms per scene by chunk, and the loop."""
    from grasping.geometry import Workspace
    from grasping.learning.config import NetConfig
    from grasping.nets import RotationNet
    from grasping.policy import GraspPolicy, deploy_chunk
    from grasping.sim.config import SimConfig

    torch.set_num_threads(1)
    size = SimConfig.preset("paper").image_px
    torch.manual_seed(0)
    model = RotationNet.from_config(NetConfig.preset("paper", role="grasp")).eval()
    ws = Workspace(size_px=size)
    rng = np.random.default_rng(0)
    depth = np.zeros((size, size), np.float32)
    for _ in range(20):
        r, c, h, w = rng.integers(0, size - 60), rng.integers(0, size - 60), *rng.integers(10, 60, 2)
        depth[r : r + h, c : c + w] = rng.uniform(0.01, 0.05)
    x = torch.from_numpy(depth)[None, None]
    chunks: dict[str, float] = {}
    choices: list[int | None] = [None, 8, 4, 2, 1]
    maps = {}
    for chunk in choices:
        policy = GraspPolicy(model, workspace=ws, chunk_size=chunk)
        maps[chunk] = policy.scores(depth)  # warm-up, and the maps to compare
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            policy.scores(depth)
            best = min(best, (time.perf_counter() - t) * 1e3)
        chunks["all" if chunk is None else str(chunk)] = round(best, 1)
        log(f"  paper, {chunk or 16} angles per call: {best:.0f} ms per scene")
    policy = GraspPolicy(model, workspace=ws)

    def loop() -> None:
        with torch.inference_mode():
            for k in policy.model_indices:
                model(x, torch.tensor([[k]]), policy.n_angles_model)

    loop()
    loop_ms = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        loop()
        loop_ms = min(loop_ms, (time.perf_counter() - t) * 1e3)
    log(f"  paper, per-angle loop: {loop_ms:.0f} ms per scene")
    chosen = deploy_chunk(device="cpu", image_px=size)
    same = all(np.array_equal(np.argmax(maps[c]), np.argmax(maps[None])) for c in choices)
    return {
        "paper_ms_wrapper": chunks["all" if chosen is None else str(chosen)],
        "paper_ms_loop": round(loop_ms, 1),
        "paper_ms_by_chunk": chunks,
        "paper_chunk_chosen": chosen or 16,
        "paper_best_chunk": min(chunks, key=chunks.get),
        "paper_same_argmax_every_chunk": bool(same),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--picks", type=int, default=150, help="picks per actor")
    ap.add_argument("--model", help="a trained model file (default: an untrained cpu-preset network)")
    ap.add_argument("--paper-repeats", type=int, default=1, help="timed runs per paper-scale measurement")
    ap.add_argument("--skip-paper", action="store_true", help="leave out the paper-scale policy timing")
    ap.add_argument("--only-paper", action="store_true", help="only the paper-scale policy timing")
    args = ap.parse_args()
    if args.only_paper:
        print(json.dumps(paper_policy_ms(args.paper_repeats)))
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    from grasping.evaluation import EvalSetup
    from grasping.sim.config import SimConfig

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        blob = model_file(args.model, Path(tmp))
    setup = EvalSetup(sim=SimConfig.preset("cpu"), seed=0, n_angles=64, n_angles_deploy=16, models={"model": blob})
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        one = pool_run(setup, args.picks, 1)
        two = pool_run(setup, 2 * args.picks, 2)
    finally:
        ray.shutdown()
    result = {
        "picks_per_s_1actor": round(one["picks_per_s"], 3),
        "picks_per_s_2actors": round(two["picks_per_s"], 3),
        "scaling_2actors": round(two["picks_per_s"] / one["picks_per_s"], 3),
        "picks_per_cpu_s_1actor": round(one["picks_per_cpu_s"], 3),
        "picks_per_cpu_s_2actors": round(two["picks_per_cpu_s"], 3),
        "policy_share": round((one["policy_share"] + two["policy_share"]) / 2, 3),
        "ms_per_pick_policy": round(one["ms_policy"], 1),
        "ms_per_pick_sim": round(one["ms_sim"], 1),
        "peak_rss_mb_per_actor": round(max(one["rss"], two["rss"]), 1),
        "pss_mb_per_actor": round(max(one["pss"], two["pss"]), 1),
        "waves_1actor": one["waves"],
        "model": "trained" if args.model else "untrained",
    }
    if not args.skip_paper:
        result.update(paper_policy_ms(args.paper_repeats))
    result["targets_met"] = {
        "scaling_ge_1_8": result["scaling_2actors"] >= 1.8,
        "policy_share_le_0_33": result["policy_share"] <= 0.33,
        **(
            {"paper_wrapper_le_loop": result["paper_ms_wrapper"] <= result["paper_ms_loop"]}
            if not args.skip_paper
            else {}
        ),
    }
    result["load_avg_1min_before"] = round(load_before, 2)
    result["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()

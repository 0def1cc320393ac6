"""Deployment latency of the rotation wrapper versus the released code's per-angle loop, and training speed.

For the ``cpu`` and ``paper`` presets (teacher/student nets at the cells' resolutions of those presets by default), one
scene's 16 deployed angles are scored (a) by the project's ``GraspPolicy``, one wrapper call of 16
images, and (b) by a plain Python loop of 16 one-angle calls, as the released code does it; both pick
the argmax outside the margins and must agree. Also: teacher training samples per second (forward_pair,
Softmax3D BCE, Adam step) at the cpu preset, and the process's peak resident memory.

Progress goes to stderr; the last line on stdout is one JSON object.

    .venv/bin/python benchmarks/policy_latency.py [--repeats 5] [--paper-repeats 2] [--threads N] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import numpy as np
import torch

from grasping.geometry import Workspace
from grasping.learning.config import NetConfig, TrainConfig
from grasping.learning.teacher import ImitationLoss
from grasping.nets import RotationNet, count_parameters
from grasping.policy import GraspPolicy
from grasping.sim.config import SimConfig
from grasping.types import Observation


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def scene(size: int, rng: np.random.Generator) -> np.ndarray:
    """A cluttered heightmap: random boxes 1-5 cm tall (content does not change the cost)."""
    depth = np.zeros((size, size), np.float32)
    for _ in range(12):
        h, w = rng.integers(size // 20 + 2, size // 6 + 3, 2)
        r, c = rng.integers(0, size - h), rng.integers(0, size - w)
        depth[r : r + h, c : c + w] = np.maximum(depth[r : r + h, c : c + w], rng.uniform(0.01, 0.05))
    return depth


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def loop_scores(policy: GraspPolicy, depth: np.ndarray) -> torch.Tensor:
    """The released code's way: one backbone call per angle; the (16, H, W) raw maps."""
    x = torch.from_numpy(depth).to(policy._device)[None, None]
    with torch.inference_mode():
        maps = [
            policy.model(x, torch.tensor([[k]], device=policy._device), policy.n_angles_model)[0, 0]
            for k in policy.model_indices
        ]
    return torch.stack(maps)


def per_angle_loop(policy: GraspPolicy, depth: np.ndarray) -> tuple[int, int, int]:
    """The released code's deployment: per-angle maps, then the argmax outside the margins."""
    scores = loop_scores(policy, depth).masked_fill(policy._banned, float("-inf"))
    k, r, c = np.unravel_index(int(scores.argmax()), tuple(scores.shape))
    return int(k), int(r), int(c)


def agreement(preset: str, size: int, *, scenes: int, device: torch.device) -> dict[str, float]:
    """Wrapper vs loop on ``scenes`` random scenes: the largest error of the raw score maps relative
    to the map's largest magnitude (float32), and on how many scenes the argmax grasp is the same."""
    torch.manual_seed(1)
    model = RotationNet.from_config(NetConfig.preset(preset)).to(device).eval()
    policy = GraspPolicy(model, workspace=Workspace(size_px=size))
    rng = np.random.default_rng(1)
    worst, same = 0.0, 0
    for _ in range(scenes):
        depth = scene(size, rng)
        with torch.inference_mode():
            x = torch.from_numpy(depth).to(policy._device)[None, None]
            wrapped = policy.model(x, policy._angles, policy.n_angles_model)[0].float()
        looped = loop_scores(policy, depth).float()
        worst = max(worst, float((wrapped - looped).abs().max() / looped.abs().max().clamp_min(1e-12)))
        best = wrapped.masked_fill(policy._banned, float("-inf"))
        k, r, c = np.unravel_index(int(best.argmax()), tuple(best.shape))
        same += (int(k), int(r), int(c)) == per_angle_loop(policy, depth)
    log(f"  {preset}: wrapper vs loop on {scenes} scenes: max relative error {worst:.2e}, same argmax on {same}")
    return {"max_rel_err": worst, "same": same, "scenes": scenes}


def time_ms(fn, *, repeats: int, device: torch.device) -> float:
    """Fastest of ``repeats`` timed runs after a warm-up (the minimum is the least noisy estimate on
    a machine shared with other work)."""
    return time_pair_ms(fn, None, repeats=repeats, device=device)[0]


def time_pair_ms(fn_a, fn_b, *, repeats: int, device: torch.device) -> tuple[float, float]:
    """Fastest run of each of two functions, timed alternately so that load from other processes hits
    both alike (these machines are shared: compare the two within one run, never across runs)."""
    fns = [f for f in (fn_a, fn_b) if f is not None]
    for fn in fns:
        fn()  # warm-up: allocator, kernels, lazy init
    sync(device)
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            sync(device)
            best[i] = min(best[i], (time.perf_counter() - t0) * 1000)
    return (best[0], best[1] if len(best) > 1 else float("nan"))


def deployment(preset: str, size: int, *, repeats: int, device: torch.device) -> dict[str, float]:
    torch.manual_seed(0)
    model = RotationNet.from_config(NetConfig.preset(preset)).to(device).eval()
    workspace = Workspace(size_px=size)
    policy = GraspPolicy(model, workspace=workspace)
    depth = scene(size, np.random.default_rng(0))
    obs = Observation(depth_m=depth, workspace=workspace)
    grasp = policy(obs)
    loop_grasp = per_angle_loop(policy, depth)
    if (grasp.angle_index, grasp.row, grasp.col) != loop_grasp:
        # Equal maths, different batch shapes: only a near-tie may flip the argmax.
        log(f"  note: wrapper chose {(grasp.angle_index, grasp.row, grasp.col)}, loop chose {loop_grasp}")
    wrapper_ms, loop_ms = time_pair_ms(
        lambda: policy(obs), lambda: per_angle_loop(policy, depth), repeats=repeats, device=device
    )
    log(
        f"  {preset}: {size} px, {count_parameters(model) / 1e6:.1f} M params: wrapper {wrapper_ms:.0f} ms, "
        f"loop {loop_ms:.0f} ms per scene (16 angles)"
    )
    return {"wrapper": wrapper_ms, "loop": loop_ms}


def training_speed(preset: str, size: int, *, steps: int, device: torch.device) -> float:
    torch.manual_seed(0)
    config = TrainConfig.preset(preset)
    model = RotationNet.from_config(NetConfig.preset(preset)).to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(1)
    b = config.batch_size
    batch = {
        "depth": torch.from_numpy(np.stack([scene(size, rng) for _ in range(b)]))[:, None].to(device),
        "row": torch.from_numpy(rng.integers(0, size, b)).to(device),
        "col": torch.from_numpy(rng.integers(0, size, b)).to(device),
        "angle_index": torch.from_numpy(rng.integers(0, 64, b)).to(device),
        "success": torch.from_numpy((rng.random(b) < 0.7).astype(np.float32)).to(device),
    }
    loss_fn = ImitationLoss.from_config(config)

    def step() -> None:
        loss = loss_fn(model, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    ms = time_ms(step, repeats=steps, device=device)
    rate = b / (ms / 1000)
    log(f"  training ({preset}, {size} px, batch {b}): {ms:.0f} ms per step, {rate:.1f} samples/s")
    return rate


def main(argv: list[str] | None = None) -> dict[str, float | int | str]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--cpu-size",
        type=int,
        default=SimConfig.preset("cpu").image_px,
        help="heightmap side at the cpu preset (px; default: the cpu cell's)",
    )
    parser.add_argument(
        "--paper-size",
        type=int,
        default=SimConfig.preset("paper").image_px,
        help="heightmap side at the paper preset (px; default: the paper cell's)",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per cpu-preset measurement (fastest kept)")
    parser.add_argument(
        "--paper-repeats",
        type=int,
        default=2,
        help="timed runs per paper-preset measurement (tens of seconds each on 2 CPU cores)",
    )
    parser.add_argument("--train-steps", type=int, default=5, help="timed training steps (fastest kept)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument(
        "--agreement-scenes",
        type=int,
        default=100,
        help="random scenes on which wrapper and loop are compared (cpu preset)",
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    log(f"device {device}, {torch.get_num_threads()} threads")
    cpu = deployment("cpu", args.cpu_size, repeats=args.repeats, device=device)
    paper = deployment("paper", args.paper_size, repeats=args.paper_repeats, device=device)
    agree = agreement("cpu", args.cpu_size, scenes=args.agreement_scenes, device=device)
    train_rate = training_speed("cpu", args.cpu_size, steps=args.train_steps, device=device)
    result = {
        "cpu_ms_wrapper": round(cpu["wrapper"], 1),
        "cpu_ms_loop": round(cpu["loop"], 1),
        "paper_ms_wrapper": round(paper["wrapper"], 1),
        "paper_ms_loop": round(paper["loop"], 1),
        "cpu_loop_over_wrapper": round(cpu["loop"] / cpu["wrapper"], 3),
        "paper_loop_over_wrapper": round(paper["loop"] / paper["wrapper"], 3),
        "cpu_max_rel_err": float(f"{agree['max_rel_err']:.3e}"),
        "cpu_same_argmax": f"{agree['same']}/{agree['scenes']}",
        "train_samples_per_s": round(train_rate, 2),
        "train_preset": "cpu",
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "cpu_size_px": args.cpu_size,
        "paper_size_px": args.paper_size,
        "angles": 16,
        "device": str(device),
        "threads": torch.get_num_threads(),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()

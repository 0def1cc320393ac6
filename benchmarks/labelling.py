"""Pseudo-labelling cost of the angles study: one pass per angle count versus one shared pass.

The angles study labels the same scenes at K = 1, 2, 4, ..., 64 angles (top-4 for the top-n study).
(a) is how it labelled before: one ``pseudo_label`` pass per K, each wrapper call scoring
batch x K images in one backbone call. (b) is ``pseudo_label_sets``: one pass at K = 64 whose maps every
smaller K reuses (each scene's K angles are the first K of one draw), backbone calls capped at
``LABEL_CHUNK_IMAGES``. Also (c): the one pass without the cap, to show what the cap alone is worth.
The labels of (a) and (b) are compared scene by scene: they must be the same grasps.

Random-weight teacher at the cpu preset's net and heightmap size (the cost does not depend on the
weights). Timed alternately in one process; compare the ratios, not the seconds, across machines.
Progress goes to stderr; the last line on stdout is one JSON object.

    .venv/bin/python benchmarks/labelling.py [--scenes 48] [--threads 1] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from grasping.learning.config import NetConfig, TrainConfig
from grasping.learning.pseudo_labels import pseudo_label, pseudo_label_sets, scene_angle_orders, scene_angle_sets
from grasping.nets import RotationNet
from grasping.sim.config import SimConfig
from grasping.step_data import LABEL_CHUNK_IMAGES

COUNTS = (1, 2, 4, 8, 16, 32, 64)
TOP_N = 4


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def scenes(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """Cluttered heightmaps: random boxes 1-5 cm tall (content does not change the cost)."""
    depth = np.zeros((n, size, size), np.float32)
    for d in depth:
        for _ in range(12):
            h, w = rng.integers(size // 20 + 2, size // 6 + 3, 2)
            r, c = rng.integers(0, size - h), rng.integers(0, size - w)
            d[r : r + h, c : c + w] = np.maximum(d[r : r + h, c : c + w], rng.uniform(0.01, 0.05))
    return depth


def main(argv: list[str] | None = None) -> dict[str, float | int | str]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=48, help="scenes labelled per measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (a labelling worker has one)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs of each way (fastest kept)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    size = SimConfig.preset("cpu").image_px
    model = RotationNet.from_config(NetConfig.preset("cpu")).eval()
    batch = TrainConfig.preset("cpu").eval_batch_size
    depths = scenes(args.scenes, size, np.random.default_rng(0))
    ids = [f"scene-{i}" for i in range(args.scenes)]
    orders = scene_angle_orders(ids, max(COUNTS), n_angles=64, seed=0)
    common = {"top_n": TOP_N, "n_angles": 64, "ban_radius_px": 2, "batch_size": batch}

    def per_count() -> dict[int, list]:
        return {
            k: pseudo_label(
                model, depths, angles_sampled=k, angle_sets=scene_angle_sets(ids, k, n_angles=64, seed=0), **common
            )
            for k in COUNTS
        }

    def shared(chunk: int | None) -> dict[int, list]:
        return pseudo_label_sets(model, depths, angle_orders=orders, angle_counts=COUNTS, chunk_size=chunk, **common)

    ways = {
        "per_count": per_count,
        "shared_chunked": lambda: shared(LABEL_CHUNK_IMAGES),
        "shared_unchunked": lambda: shared(None),
    }
    best = {name: float("inf") for name in ways}
    out: dict[str, dict[int, list]] = {}
    for rep in range(args.repeats):
        for name, fn in ways.items():
            t0 = time.perf_counter()
            out[name] = fn()
            best[name] = min(best[name], time.perf_counter() - t0)
            log(f"  run {rep + 1}: {name:17s} {best[name]:6.1f} s")

    def grasps(labels: dict[int, list]) -> dict[int, list[tuple[int, int, int, int, int]]]:
        return {
            k: [(lab.scene_index, lab.rank, lab.row, lab.col, lab.angle_index) for lab in v] for k, v in labels.items()
        }

    a, b = grasps(out["per_count"]), grasps(out["shared_chunked"])
    same = sum(x == y for k in COUNTS for x, y in zip(a[k], b[k]))
    total = sum(len(a[k]) for k in COUNTS)
    images = args.scenes * sum(COUNTS)
    log(
        f"  {args.scenes} scenes, K = {COUNTS}, top-{TOP_N}: per-count passes score {images} images, the shared "
        f"pass {args.scenes * max(COUNTS)}; same labels {same}/{total}"
    )
    return {
        "per_count_s": round(best["per_count"], 2),
        "shared_chunked_s": round(best["shared_chunked"], 2),
        "shared_unchunked_s": round(best["shared_unchunked"], 2),
        "per_count_over_shared": round(best["per_count"] / best["shared_chunked"], 3),
        "unchunked_over_chunked": round(best["shared_unchunked"] / best["shared_chunked"], 3),
        "same_labels": f"{same}/{total}",
        "scenes": args.scenes,
        "chunk_images": LABEL_CHUNK_IMAGES,
        "threads": torch.get_num_threads(),
        "size_px": size,
    }


if __name__ == "__main__":
    print(json.dumps(main()))

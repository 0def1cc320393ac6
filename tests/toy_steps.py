"""Toy step functions for the platform's tests: small, real (files, artifacts, metrics, .rrd), no grasping.

Steps are referenced as ``tests.toy_steps:NAME``; the test session puts the checkout on the Ray
workers' PYTHONPATH (see conftest.py). Every step takes a ``salt`` so that each test's trials get their own
content keys and are not reused from another test's sweep in the shared MLflow server.
"""

from __future__ import annotations

import json
import os
import random
import time
from pathlib import Path
from typing import Any, Literal


def make_data(ctx: Any, n: int, offset: float = 0.0, salt: str = "") -> dict[str, Any]:
    """Write ``n`` seeded numbers to data/values.json and log it as an artifact directory."""
    rng = random.Random(ctx.seed)
    values = [offset + rng.random() for _ in range(n)]
    out = ctx.workdir / "data"
    out.mkdir()
    (out / "values.json").write_text(json.dumps(values))
    ctx.log_artifact(out, "data")
    ctx.log_params({"n_written": n, "meta": {"offset": offset}})
    ctx.log_metrics({"mean": sum(values) / n})
    return {"n": n, "mean": sum(values) / n, "cpus": ctx.cpus, "pid": os.getpid()}


def train(ctx: Any, lr: float, epochs: int = 2, fail_at: float | None = None, salt: str = "") -> dict[str, Any]:
    """Read the data artifact, 'train' for a few epochs (metrics per step), keep a checkpoint file."""
    if fail_at is not None and lr == fail_at:
        raise ValueError(f"toy training diverged at lr={lr}")
    started = time.time()
    data = ctx.upstream("data")
    values = json.loads((data.artifact("data") / "values.json").read_text())
    assert len(values) == data.result["n"] == data.params["n"]
    loss = sum(values)
    for epoch in range(epochs):
        loss *= 1.0 - lr
        ctx.log_metrics({"loss": loss}, step=epoch)
    (ctx.checkpoint_dir / "last.json").write_text(json.dumps({"loss": loss}))
    time.sleep(0.2)  # long enough that overlapping trials would show in _started/_ended
    return {"loss": loss, "lr_used": lr, "epochs": epochs, "seed": ctx.seed, "scale": ctx.scale,
            "_started": started, "_ended": time.time()}  # fmt: skip


def distill(ctx: Any, k: int = 1, salt: str = "") -> dict[str, Any]:
    teacher = ctx.upstream("train")
    return {"student_loss": teacher.result["loss"] / (k + 1), "teacher_lr": teacher.params["lr"]}


def evaluate(ctx: Any, episodes: int = 1, salt: str = "") -> dict[str, Any]:
    """Check lineage (the student's teacher is our teacher), log real .rrd episodes, return a table."""
    import rerun as rr

    teacher, student = ctx.upstream("train"), ctx.upstream("distill")
    if student.result["teacher_lr"] != teacher.params["lr"]:
        raise AssertionError("evaluate got a student of another teacher")
    for i in range(episodes):
        path = ctx.workdir / f"episode_{i:03d}.rrd"
        rec = rr.RecordingStream("toy-episode")
        rec.save(path)
        for t in range(3):
            rec.set_time("step", sequence=t)
            rec.log("score", rr.Scalars([float(t) * teacher.params["lr"]]))
        rec.flush()
        del rec
        ctx.log_episode(path)
    squares = ctx.map(_square, [1, 2, 3])
    return {
        "table": {"score": 1.0 - student.result["student_loss"] / 10.0, "lr": teacher.params["lr"], "method": "toy"},
        "ignored_top_level": 5,
        "_private": 1,
        "squares": squares,
    }


def record_episode(ctx: Any, n: int = 1, salt: str = "") -> dict[str, Any]:
    """Log ``n`` real rerun recordings as episodes, no upstream needed."""
    import rerun as rr

    for i in range(n):
        path = ctx.workdir / f"ep{i}.rrd"
        rec = rr.RecordingStream("toy-replay")
        rec.save(path)
        rec.set_time("step", sequence=0)
        rec.log("points", rr.Points3D([[0.0, 0.0, float(i)]]))
        rec.flush()
        del rec
        ctx.log_episode(path)
    return {"episodes": n}


def _square(x: int) -> int:
    return x * x


def summarize(ctx: Any, salt: str = "") -> dict[str, Any]:
    return {"ok": True, "long_float": 3.14159265, "big": 123456, "_hidden": 0}


def flaky_crash(ctx: Any, salt: str = "") -> dict[str, Any]:
    """Kill its own worker on the first attempt; the checkpoint dir tells the retry it was tried."""
    marker = ctx.checkpoint_dir / "attempted"
    if not marker.exists():
        marker.write_text("1")
        os._exit(1)
    return {"attempts": 2}


def flaky_raise(ctx: Any, salt: str = "") -> dict[str, Any]:
    marker = ctx.checkpoint_dir / "raised"
    if not marker.exists():
        marker.write_text("1")
        raise ValueError("first attempt fails on purpose")
    return {"attempts": 2}


def not_a_dict(ctx: Any, salt: str = "") -> list[int]:
    return [1, 2, 3]


# Signatures for the spec validation tests.


def typed(ctx: Any, rate: float, count: int, mode: Literal["a", "b"] = "a", path: Path | None = None) -> dict:
    return {}


def open_kwargs(ctx: Any, **kwargs: Any) -> dict:
    return dict(kwargs)


def wants_seed(ctx: Any, seed: int) -> dict:
    return {}


NOT_CALLABLE = 3

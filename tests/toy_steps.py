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
from typing import Annotated, Any, Literal

from annotated_types import Ge, Interval

SCALES = ("smoke", "cpu", "paper")
"""The scales the toy steps run at (``ablations.scales``): the names the tests pass as --scale."""

# A test's salt is a random hex string written unquoted into YAML: all digits, it reads back as an int.
Salt = str | int


def make_data(ctx: Any, n: int, offset: float = 0.0, salt: Salt = "") -> dict[str, Any]:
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


def train(ctx: Any, lr: float, epochs: int = 2, fail_at: float | None = None, salt: Salt = "") -> dict[str, Any]:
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
    return {
        "loss": loss,
        "lr_used": lr,
        "epochs": epochs,
        "seed": ctx.seed,
        "scale": ctx.scale,
        "_started": started,
        "_ended": time.time(),
    }


def learn(ctx: Any, lr: float, salt: Salt = "") -> dict[str, Any]:
    """Reads its inputs by the names it declares (``step_inputs``), whatever the study calls the stages."""
    values = json.loads((ctx.upstream("data").artifact("data") / "values.json").read_text())
    try:
        prior = ctx.upstream("prior").result["loss"]
    except KeyError:  # the optional input is not given
        prior = 0.0
    return {"loss": sum(values) * (1.0 - lr) + prior, "data_stage": ctx.upstream("data").stage}


learn.step_inputs = {"data": True, "prior": False}  # type: ignore[attr-defined]


def distill(ctx: Any, k: int = 1, salt: Salt = "") -> dict[str, Any]:
    teacher = ctx.upstream("train")
    return {"student_loss": teacher.result["loss"] / (k + 1), "teacher_lr": teacher.params["lr"]}


def evaluate(ctx: Any, episodes: int = 1, salt: Salt = "") -> dict[str, Any]:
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


def record_episode(ctx: Any, n: int = 1, salt: Salt = "") -> dict[str, Any]:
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


def summarize(ctx: Any, salt: Salt = "") -> dict[str, Any]:
    return {"ok": True, "long_float": 3.14159265, "big": 123456, "_hidden": 0}


def flaky_crash(ctx: Any, salt: Salt = "") -> dict[str, Any]:
    """Kill its own worker on the first attempt; the checkpoint dir tells the retry it was tried."""
    marker = ctx.checkpoint_dir / "attempted"
    if not marker.exists():
        marker.write_text("1")
        os._exit(1)
    return {"attempts": 2}


def flaky_raise(ctx: Any, salt: Salt = "") -> dict[str, Any]:
    marker = ctx.checkpoint_dir / "raised"
    if not marker.exists():
        marker.write_text("1")
        raise ValueError("first attempt fails on purpose")
    return {"attempts": 2}


def not_a_dict(ctx: Any, salt: Salt = "") -> list[int]:
    return [1, 2, 3]


# Signatures for the spec validation tests.


def typed(ctx: Any, rate: float, count: int, mode: Literal["a", "b"] = "a", path: Path | None = None) -> dict:
    return {}


def bounded(ctx: Any, fraction: Annotated[float, Interval(gt=0, le=1)], n: Annotated[int, Ge(1)] = 1) -> dict:
    """Parameters whose ranges are in the signature: the study file is refused at load outside them."""
    return {"fraction": fraction, "n": n}


def open_kwargs(ctx: Any, **kwargs: Any) -> dict:
    return dict(kwargs)


def wants_seed(ctx: Any, seed: int) -> dict:
    return {}


NOT_CALLABLE = 3


# Steps and work functions for the fault, pool, cluster and PostgreSQL tests. Synchronisation with the test
# goes through files: a step writes where it is (pid) and waits for a file the test writes, never a sleep.


def announce(path: Path, text: str) -> None:
    """Write ``path`` atomically: a test polling for it never reads it empty or half written."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.rename(path)


def wait_for(path: Path, timeout_s: float = 120.0) -> None:
    """Block until ``path`` exists (the test's go-ahead), polling; fails loudly rather than hanging."""
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if time.monotonic() > deadline:
            raise TimeoutError(f"waited {timeout_s:g} s for {path}")
        time.sleep(0.02)


def checkpointed(ctx: Any, epochs: int, hold_at: int, signal_dir: str, salt: Salt = "") -> dict[str, Any]:
    """Train ``epochs`` toy epochs, checkpointing each; the first attempt parks after ``hold_at`` epochs.

    Parking writes ``<signal_dir>/<trial>.pid`` (the test SIGKILLs that pid). A retry resumes from the
    checkpoint, so every epoch's metric is logged exactly once across attempts.
    """
    sig = Path(signal_dir)
    state_file = ctx.checkpoint_dir / "state.json"
    state = json.loads(state_file.read_text()) if state_file.exists() else {"epoch": 0, "attempts": 0}
    resumed_from = state["epoch"]
    state["attempts"] += 1
    state_file.write_text(json.dumps(state))
    for epoch in range(state["epoch"], epochs):
        ctx.log_metrics({"epoch_loss": 1.0 / (epoch + 1)}, step=epoch)
        state["epoch"] = epoch + 1
        state_file.write_text(json.dumps(state))
        if state["attempts"] == 1 and epoch + 1 == hold_at:
            announce(sig / f"{salt}-{ctx.seed}.pid", str(os.getpid()))
            wait_for(sig / "never")  # the test kills this process while it waits here
    with open(sig / "completions.txt", "a") as f:
        f.write(f"{salt}-{ctx.seed}\n")
    return {"epochs": state["epoch"], "attempts": state["attempts"], "resumed_from": resumed_from}


def gated(ctx: Any, i: int, signal_dir: str, hold: int = -1, salt: Salt = "") -> dict[str, Any]:
    """Trial ``i``; trial ``hold`` announces itself (``started-<i>``) and waits for ``<signal_dir>/go``."""
    sig = Path(signal_dir)
    announce(sig / f"started-{i}", str(os.getpid()))
    if i == hold:
        wait_for(sig / "go")
    with open(sig / "completions.txt", "a") as f:
        f.write(f"{i}\n")
    return {"i": i}


def where(ctx: Any, i: int = 0, salt: Salt = "") -> dict[str, Any]:
    """Which node ran this trial, what that node offers, and from where this code was imported."""
    import ablations
    import rates
    import ray

    node_id = ray.get_runtime_context().get_node_id()
    node = next(n for n in ray.nodes() if n["NodeID"] == node_id)
    return {
        "node_id": node_id,
        "node_has_robot_cell": node["Resources"].get("robot_cell", 0) >= 1,
        "marker": os.environ.get("TOY_NODE_MARKER", ""),
        "toy_steps_file": __file__,
        # the platform's packages a step may import (grasping.stats imports rates)
        "platform_files": {"ablations": ablations.__file__, "rates": rates.__file__},
        "cwd": os.getcwd(),
    }


def chatty(
    ctx: Any, n_steps: int, width: int, i: int = 0, barrier_dir: str = "", parties: int = 0, salt: Salt = ""
) -> dict[str, Any]:
    """Log ``n_steps`` x ``width`` metrics, one batch per step (a trial that talks to the server a lot).

    With a ``barrier_dir``, first wait until ``parties`` trials have arrived: they then all log at once.
    """
    if barrier_dir:
        here = Path(barrier_dir)
        (here / f"arrived-{i}").write_text("")
        deadline = time.monotonic() + 180
        while len(list(here.glob("arrived-*"))) < parties:
            if time.monotonic() > deadline:
                raise TimeoutError(f"only {len(list(here.glob('arrived-*')))} of {parties} trials arrived")
            time.sleep(0.02)
    for step in range(n_steps):
        ctx.log_metrics({f"m{j}": float(step * width + j) for j in range(width)}, step=step)
    return {"logged": n_steps * width}


def noop(ctx: Any, i: int = 0, salt: Salt = "") -> dict[str, Any]:
    return {"i": i}


def pooled_eval(ctx: Any, n: int, num_workers: int = 2, salt: Salt = "") -> dict[str, Any]:
    """Spread ``n`` items over ``ctx.map``'s actor pool; report which processes did them."""
    out = ctx.map(pool_item, list(range(n)), num_workers=num_workers)
    return {"values": [v for v, _ in out], "pids": sorted({p for _, p in out})}


def pool_item(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


class KillableItem:
    """A pool work function: item ``victim``'s first attempt parks (writing its pid) until killed.

    Every attempt and every completion is appended to files, so the test can count them.
    """

    def __init__(self, signal_dir: str, victim: int) -> None:
        self.sig = Path(signal_dir)
        self.victim = victim

    def __call__(self, x: int) -> dict[str, Any]:
        first = not (self.sig / f"attempted-{x}").exists()
        (self.sig / f"attempted-{x}").write_text(str(os.getpid()))
        with open(self.sig / "attempts.txt", "a") as f:
            f.write(f"{x} {os.getpid()} {os.environ.get('ABLATIONS_POOL_WORKER', '')}\n")
        if x == self.victim and first:
            announce(self.sig / "victim.pid", str(os.getpid()))
            wait_for(self.sig / "never")
        with open(self.sig / "completions.txt", "a") as f:
            f.write(f"{x}\n")
        return {"x": x, "square": x * x, "pid": os.getpid(), "env": os.environ.get("TOY_POOL_ENV", "")}


def fails_on(x: int) -> int:
    if x == 3:
        raise KeyError(f"item {x} is bad")
    return x


def log_tiny_model(ctx: Any, salt: Salt = "") -> dict[str, Any]:
    """Log a real (tiny) torch model through ``ctx.log_model``."""
    import torch

    torch.manual_seed(ctx.seed)
    model = torch.nn.Linear(3, 2)
    uri = ctx.log_model(model, name="tiny")
    return {"model_uri": uri, "weight_sum": float(model.weight.detach().sum())}


def resume_elsewhere(ctx: Any, salt: Salt = "") -> dict[str, Any]:
    """First attempt: checkpoint, wait until the platform mirrored it to the run, wipe the local copy (as
    if the retry landed on another node) and die. The retry must find the checkpoint again."""
    from mlflow import MlflowClient

    state = ctx.checkpoint_dir / "state.json"
    if state.exists():
        return {"resumed_with": json.loads(state.read_text()), "pid": os.getpid()}
    tmp = ctx.checkpoint_dir / "state.json.tmp"
    tmp.write_text(json.dumps({"epoch": 3, "pid": os.getpid()}))
    tmp.rename(state)  # atomic, as checkpoints should be written
    client = MlflowClient()
    deadline = time.monotonic() + 120
    while not client.list_artifacts(ctx.run_id, "checkpoint"):
        if time.monotonic() > deadline:
            raise TimeoutError("the checkpoint was never mirrored to the run")
        time.sleep(0.05)
    for path in ctx.checkpoint_dir.iterdir():
        path.unlink()
    os._exit(1)


def gathered_losses(ctx: Any, stage: str = "train", salt: Salt = "") -> dict[str, Any]:
    """Every gathered trial of ``stage``: its name, its lr and the loss it returned."""
    return {"losses": {up.name: [up.params["lr"], up.result["loss"]] for up in ctx.gathered(stage)}}


def live(ctx: Any, signal_dir: str, salt: Salt = "") -> dict[str, Any]:
    """Log an epoch's metric (sent at once), then loss points and progress (queued), then wait for ``go``:
    what a reader sees of a trial that is still running."""
    sig = Path(signal_dir)
    ctx.report_progress(done=1, total=8, unit="epoch")
    ctx.log_metrics({"val_score": 0.5}, step=2)
    for step in range(1, 31):
        ctx.log_metrics({"step_loss": 1.0 / step}, step=step, batched=True)
    time.sleep(0.3)  # the count moves over time: the display has a rate to give an ETA from
    ctx.report_progress(done=3, total=8, unit="epoch")
    announce(sig / "logged", str(os.getpid()))
    wait_for(sig / "go")
    return {"waited": True}

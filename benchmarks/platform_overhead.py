"""Platform overhead per trial, and metrics per second, through a real ``mlflow server`` and a real Ray.

100 no-op trials as one sweep (each: a Ray task, an MLflow child run with its params, tags, the
``result.json`` artifact and a terminal status), after a warm-up sweep so that worker start-up is not
counted. ``overhead_s_per_trial`` is the sweep's wall time over the number of trials; the driver's own
phases are reported too. ``metrics_per_s`` is what ``ctx.log_metrics`` sustains (10 metrics per step,
one request per step) from one client; ``metrics_per_s_single`` is one metric per request, and
``metrics_per_s_4_clients`` four such writers at once (as concurrent trials are).

Run: ``.venv/bin/python benchmarks/platform_overhead.py [--trials 100]``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent

STUDY = """\
name: overhead-{tag}
stages:
  noop:
    step: platform_overhead:noop
    params: {{tag: "{tag}"}}
    grid: {{i: {grid}}}
"""


def noop(ctx: Any, i: int, tag: str) -> dict[str, Any]:
    """The trial: nothing but its return value (the platform's cost is all that is measured)."""
    return {"i": i}


def _sweep(root: Path, uri: str, tag: str, n: int) -> tuple[float, Any]:
    from ablations.spec import load_study
    from ablations.sweep import run_sweep
    from rich.console import Console

    study = root / f"{tag}.yaml"
    study.write_text(STUDY.format(tag=tag, grid=list(range(n))))
    console = Console(file=open(os.devnull, "w"), width=120)  # noqa: SIM115 - the display is not measured
    started = time.perf_counter()
    out = run_sweep(load_study(study), tracking_uri=uri, runs_root=root / "runs", console=console)
    wall = time.perf_counter() - started
    if out.exit_code != 0 or out.ran != n:
        raise RuntimeError(f"sweep {tag}: exit {out.exit_code}, ran {out.ran} of {n}")
    return wall, out


def _metrics_rate(uri: str, *, steps: int, width: int, clients: int = 1) -> float:
    """Metrics per second that ``clients`` concurrent writers (one run each) get through the server."""
    from concurrent.futures import ThreadPoolExecutor

    from ablations.track import log_metrics
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.create_experiment(f"metrics-{time.time_ns()}")
    runs = [client.create_run(exp).info.run_id for _ in range(clients)]

    def write(run_id: str) -> None:
        for step in range(steps):
            log_metrics(client, run_id, {f"m{j}": float(step + j) for j in range(width)}, step=step)

    started = time.perf_counter()
    with ThreadPoolExecutor(max_workers=clients) as pool:
        list(pool.map(write, runs))
    elapsed = time.perf_counter() - started
    assert all(len(client.get_metric_history(r, "m0")) == steps for r in runs)  # every value arrived
    return clients * steps * width / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--cpus", type=int, default=os.cpu_count() or 2, help="Ray CPUs (default: all)")
    args = parser.parse_args()

    # Workers import this file's noop step by module name.
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE), *filter(None, [os.environ.get("PYTHONPATH")])])
    sys.path.insert(0, str(HERE))
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray
    from ablations.server import start_server, stop_server

    with tempfile.TemporaryDirectory(prefix="overhead-") as tmp:
        root = Path(tmp)
        proc, info = start_server(root / "server")
        try:
            ray.init(
                address="local",
                num_cpus=args.cpus,
                include_dashboard=False,
                logging_level="WARNING",
                log_to_driver=False,
            )
            tag = f"{os.getpid()}-{time.time_ns()}"
            warm_wall, _ = _sweep(root, info.uri, f"warm-{tag}", 2 * args.cpus)
            wall, _ = _sweep(root, info.uri, f"main-{tag}", args.trials)
            rate = _metrics_rate(info.uri, steps=200, width=10)
            rate_single = _metrics_rate(info.uri, steps=200, width=1)
            rate_4 = _metrics_rate(info.uri, steps=100, width=10, clients=4)
        finally:
            ray.shutdown()
            stop_server(proc)
    result = {
        "trials": args.trials,
        "ray_cpus": args.cpus,
        "machine_cpus": os.cpu_count(),
        "sweep_wall_s": round(wall, 3),
        "warmup_wall_s": round(warm_wall, 3),
        "overhead_s_per_trial": round(wall / args.trials, 4),
        "target_s_per_trial": 0.5,
        "metrics_per_s": round(rate, 1),
        "metrics_per_s_single": round(rate_single, 1),
        "metrics_per_s_4_clients": round(rate_4, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()

"""Session fixtures shared by every test module: one real MLflow server and one real local Ray.

- ``mlflow_server``: an ``mlflow server`` subprocess on 127.0.0.1 (free port, SQLite and proxied
  artifacts in a temp dir); yields its URI and sets ``MLFLOW_TRACKING_URI`` for the session.
- ``ray_session``: ``ray.init(num_cpus=2, include_dashboard=False)`` once, shut down at the end. Its
  workers have the checkout on PYTHONPATH, so toy steps (``tests.toy_steps:make_data``) import there
  too, whatever their working directory.
- ``subprocess_env``: the environment for a CLI subprocess that must import the toy steps.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).resolve().parent
REPO_ROOT = TESTS_DIR.parent


def worker_env() -> dict[str, str]:
    """The environment a subprocess or Ray worker needs to import the toy steps (``tests`` package)."""
    env = dict(os.environ)
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *(p for p in paths if p != str(REPO_ROOT))])
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    env["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"
    env["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = "false"
    return env


@pytest.fixture(scope="session")
def subprocess_env() -> dict[str, str]:
    return worker_env()


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from ablations.server import start_server, stop_server

    root = tmp_path_factory.mktemp("mlflow-server")
    proc, info = start_server(root)
    previous = os.environ.get("MLFLOW_TRACKING_URI")
    os.environ["MLFLOW_TRACKING_URI"] = info.uri
    try:
        yield info.uri
    finally:
        if previous is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = previous
        stop_server(proc)


@pytest.fixture(scope="session")
def ray_session() -> Iterator[None]:
    import ray

    if ray.is_initialized():
        yield
        return
    # Workers inherit the driver's environment at ray.init: set what they need first.
    os.environ.update(
        {
            k: v
            for k, v in worker_env().items()
            if k
            in (
                "PYTHONPATH",
                "RAY_USAGE_STATS_ENABLED",
                "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT",
                "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR",
            )
        }
    )
    # address="local": never attach to a cluster some `ray start` left on this machine.
    ray.init(
        address="local",
        num_cpus=2,
        resources={"robot_cell": 1},
        include_dashboard=False,
        logging_level="WARNING",
        log_to_driver=False,
    )  # robot_cell: the node the hardware actor needs (tests/test_cell_*.py)
    try:
        yield
    finally:
        ray.shutdown()

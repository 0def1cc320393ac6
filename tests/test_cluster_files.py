"""The files in cluster/: each parses, is commented, and they agree with each other and with the CLI."""

from __future__ import annotations

import json
import re
import shlex
import urllib.parse
from pathlib import Path
from typing import Any

import pytest
import yaml
from ablations.cli import build_parser

from tests.conftest import REPO_ROOT

CLUSTER = REPO_ROOT / "cluster"
IMAGE = "grasping-student:0.1.0"
THIRD_PARTY = ("postgres:", "minio/")


def _docs(path: Path) -> list[Any]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def _all_yaml() -> list[Path]:
    return sorted([*CLUSTER.rglob("*.yaml"), *CLUSTER.rglob("*.yml")])


def _find(node: Any, key: str) -> list[Any]:
    """Every value under ``key`` anywhere in a parsed document."""
    found = []
    if isinstance(node, dict):
        for k, v in node.items():
            if k == key:
                found.append(v)
            found += _find(v, key)
    elif isinstance(node, list):
        for v in node:
            found += _find(v, key)
    return found


def _kind(kind: str, name: str | None = None) -> dict:
    docs = [d for p in _all_yaml() for d in _docs(p) if isinstance(d, dict) and d.get("kind") == kind]
    docs = [d for d in docs if name is None or d["metadata"]["name"] == name]
    assert len(docs) == 1, f"expected one {kind} {name or ''} in cluster/, found {len(docs)}"
    return docs[0]


def _flag(command: list[str], flag: str) -> str:
    (value,) = [c.split("=", 1)[1] for c in command if c.startswith(f"{flag}=")]
    return value


def test_every_file_parses_and_is_commented() -> None:
    files = _all_yaml()
    names = {p.relative_to(CLUSTER).as_posix() for p in files}
    assert {"ray.yaml", "compose.yaml", "kuberay/raycluster.yaml", "kuberay/rayjob.yaml", "k8s/mlflow.yaml"} <= names
    for path in [*files, CLUSTER / "Dockerfile", CLUSTER / "join_cell.sh"]:
        lines = path.read_text().splitlines()
        first = lines[1] if lines[0].startswith("#!") else lines[0]
        assert first.startswith("# "), f"{path} does not open with a comment saying what it is"
        assert _docs(path) if path.suffix in (".yaml", ".yml") else True


def test_every_part_runs_the_one_project_image() -> None:
    images = {img for p in _all_yaml() for d in _docs(p) for img in _find(d, "image")}
    assert {i for i in images if not i.startswith(THIRD_PARTY)} == {IMAGE}
    assert {i for i in images if i.startswith("postgres:")} == {"postgres:15"}  # one version: compose and k8s
    dockerfile = (CLUSTER / "Dockerfile").read_text()
    assert f"-t {IMAGE} " in dockerfile and re.search(r"^FROM python:3\.11", dockerfile, re.M)
    for needed in ("psycopg2-binary", "boto3", "COPY platform platform", "COPY experiments experiments"):
        assert needed in dockerfile


def test_ray_launcher_config() -> None:
    (cfg,) = _docs(CLUSTER / "ray.yaml")
    assert cfg["head_node_type"] in cfg["available_node_types"]
    assert cfg["docker"]["image"] == IMAGE
    for name, node in cfg["available_node_types"].items():
        if name != cfg["head_node_type"]:
            assert 0 <= node["min_workers"] <= node["max_workers"] <= cfg["max_workers"]
    head = " ".join(cfg["head_start_ray_commands"])
    assert "ray start --head" in head and "--port=6379" in head and "--disable-usage-stats" in head
    assert "--address=$RAY_HEAD_IP:6379" in " ".join(cfg["worker_start_ray_commands"])
    # The cell joins by hand, with the robot_cell resource, to the same head port.
    join = (CLUSTER / "join_cell.sh").read_text()
    (resources,) = re.findall(r"--resources='([^']+)'", join)
    assert json.loads(resources) == {"robot_cell": 1} and "ray start --address=" in join


def test_kuberay_cluster_and_job_agree() -> None:
    cluster, job = _kind("RayCluster"), _kind("RayJob")
    groups = {g["groupName"]: g for g in cluster["spec"]["workerGroupSpecs"]}
    cell = groups["cell"]
    # KubeRay passes rayStartParams through a shell: the JSON is quoted once more.
    assert json.loads(json.loads(cell["rayStartParams"]["resources"])) == {"robot_cell": 1}
    assert cell["replicas"] == cell["minReplicas"] == cell["maxReplicas"] == 1
    assert all("resources" not in g["rayStartParams"] for name, g in groups.items() if name != "cell")
    assert job["spec"]["clusterSelector"]["ray.io/cluster"] == cluster["metadata"]["name"]
    assert job["metadata"]["namespace"] == cluster["metadata"]["namespace"]

    uris = {e["value"] for env in _find(cluster, "env") for e in env if e["name"] == "MLFLOW_TRACKING_URI"}
    assert len(uris) == 1
    (uri,) = uris
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[:2] == ["ablations", "sweep"]
    args = build_parser().parse_args(argv[1:])  # the CLI accepts the job's command line
    assert args.tracking_uri == uri and (REPO_ROOT / args.file).is_file()
    # The URI names the MLflow Service of k8s/mlflow.yaml.
    parsed = urllib.parse.urlparse(uri)
    service = _kind("Service", "mlflow")
    assert parsed.hostname == f"mlflow.{service['metadata']['namespace']}.svc.cluster.local"
    assert parsed.port == service["spec"]["ports"][0]["port"] == 5000


def _check_mlflow_command(command: list[str], env: dict[str, str], *, postgres: str, minio: str, bucket: str) -> None:
    assert command[:2] == ["mlflow", "server"]
    store = urllib.parse.urlparse(_flag(command, "--backend-store-uri"))
    assert store.scheme == "postgresql+psycopg2" and f"{store.hostname}:{store.port}" == postgres
    assert _flag(command, "--artifacts-destination") == f"s3://{bucket}"
    endpoint = urllib.parse.urlparse(env["MLFLOW_S3_ENDPOINT_URL"])
    assert f"{endpoint.hostname}:{endpoint.port}" == minio
    assert _flag(command, "--port") == "5000"


@pytest.mark.parametrize("where", ["compose", "k8s"])
def test_mlflow_server_points_at_its_postgres_and_bucket(where: str) -> None:
    if where == "compose":
        (compose,) = _docs(CLUSTER / "compose.yaml")
        services = compose["services"]
        assert services["mlflow"]["depends_on"]["postgres"] == {"condition": "service_healthy"}
        make = " ".join(services["make-bucket"]["command"])
        command, env = services["mlflow"]["command"], services["mlflow"]["environment"]
        postgres, minio = "postgres:5432", "minio:9000"
        assert "postgres" in services and "minio" in services
    else:
        make = " ".join(_kind("Job", "make-bucket")["spec"]["template"]["spec"]["containers"][0]["args"])
        container = _kind("Deployment", "mlflow")["spec"]["template"]["spec"]["containers"][0]
        command = container["command"]
        env = {e["name"]: e.get("value", "") for e in container["env"]}
        pg, mn = _kind("Service", "postgres"), _kind("Service", "minio")
        postgres = f"{pg['metadata']['name']}:{pg['spec']['ports'][0]['port']}"
        minio = f"{mn['metadata']['name']}:{mn['spec']['ports'][0]['port']}"
    (bucket,) = re.findall(r"mc mb --ignore-existing store/(\S+)", make)
    assert f"http://{minio}" in make
    _check_mlflow_command(command, env, postgres=postgres, minio=minio, bucket=bucket)

"""Side-by-side affordance maps of a teacher and its student on the same validation scenes.

The two models' ``model/model.pt`` artifacts and a shard of the dataset artifact they were trained from
are fetched through the tracking server; the maps are what the deployment policy sees
(``grasping.policy.GraspPolicy``: Softmax3D over the deployed angles and the graspable pixels), shown
as the best angle's probability at each pixel, with the policy's chosen grasp drawn on top. The student
is expected to be far more peaked (the paper's confidence result): each map says its largest
probability and its entropy.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from dashboards.aggregate import Missing
from dashboards.collect import STUDENT, TEACHER, SweepData, TrialRun
from dashboards.figures import Rendered, to_png

MODEL_FILE = "model/model.pt"
DATASET_DIR = "dataset"
SPLITS_FILE = "splits.json"
TITLE = "Affordance maps: teacher vs student on the same scenes"


def _has(client: MlflowClient, run_id: str, path: str) -> bool:
    folder, _, name = path.rpartition("/")
    try:
        return any(a.path == path for a in client.list_artifacts(run_id, folder or None))
    except MlflowException:
        return False


def pick_pair(data: SweepData, client: MlflowClient) -> tuple[TrialRun, TrialRun, TrialRun] | Missing:
    """(teacher, student, data run) of the first student whose teacher and dataset are at hand."""
    students = data.of_role(STUDENT)
    if not students:
        return Missing(f"no finished runs of a student stage (stages: {', '.join(data.stages) or 'none'})")
    for student in students:
        teacher = data.ancestor(student, TEACHER)
        if teacher is None or not teacher.run_id or not student.run_id:
            continue
        if not (_has(client, teacher.run_id, MODEL_FILE) and _has(client, student.run_id, MODEL_FILE)):
            continue
        # the nearest ancestor that logged a dataset
        source = data.ancestor(student, where=lambda t: _has(client, t.run_id or "", f"{DATASET_DIR}/_dataset.json"))
        if source is not None:
            return teacher, student, source
    return Missing(f"no student run with a teacher ancestor, both with a {MODEL_FILE} artifact, and a dataset artifact upstream")


def _scenes(client: MlflowClient, data_run: TrialRun, workdir: Path, count: int) -> tuple[Any, list[int]]:
    """The first shard of the dataset (enough for a few scenes) and the rows of up to ``count`` scenes,
    human-labelled validation scenes if there are enough of them."""
    from grasping.data import read_dataset

    rid = data_run.run_id or ""
    local = workdir / "dataset"
    local.mkdir(parents=True, exist_ok=True)
    # A file is downloaded into the folder given, by its base name.
    client.download_artifacts(rid, f"{DATASET_DIR}/_dataset.json", str(local))
    shards = sorted(a.path for a in client.list_artifacts(rid, DATASET_DIR) if a.path.endswith(".parquet"))
    if shards:
        client.download_artifacts(rid, shards[0], str(local))
    table = read_dataset(local, load_rgb=False)
    val: set[str] = set()
    if _has(client, rid, SPLITS_FILE):
        val = set(json.loads(Path(client.download_artifacts(rid, SPLITS_FILE, str(workdir))).read_text()).get("val", []))
    first: dict[str, int] = {}
    for i, sid in enumerate(table.scene_id):
        first.setdefault(sid, i)
    preferred = [i for sid, i in first.items() if sid in val and table.source[i] == "human"]
    pool = preferred if len(preferred) >= count else list(first.values())
    # Spread over the pool: neighbouring scenes of one bin-clearing epoch look alike.
    picks = np.unique(np.linspace(0, len(pool) - 1, num=min(count, len(pool))).round().astype(int)) if pool else []
    rows = [pool[k] for k in picks]
    return table, rows


def _policy(path: Path, table: Any) -> Any:
    from grasping.learning.persist import load_model
    from grasping.policy import GraspPolicy
    from grasping.presets import scale

    model = load_model(path)
    name = model.meta.get("scale")
    deploy = scale(name).n_angles_deploy if isinstance(name, str) else 16
    return GraspPolicy(model, workspace=table.workspace, n_angles_deploy=deploy, n_angles_model=table.n_angles)


def _entropy(p: np.ndarray) -> float:
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def affordance_figure(data: SweepData, *, workdir: Path, scenes: int = 3) -> Rendered | Missing:
    """Heightmap | teacher | student for ``scenes`` scenes, or what is missing to draw them."""
    from grasping.types import Observation
    from grasping.viz import grasp_strips_px

    client = MlflowClient(tracking_uri=data.tracking_uri)
    pair = pick_pair(data, client)
    if isinstance(pair, Missing):
        return pair
    teacher, student, data_run = pair
    table, rows = _scenes(client, data_run, workdir, scenes)
    if not rows:
        return Missing(f"the dataset of run {data_run.run_id} has no scenes in its first shard")
    policies = {}
    for role, trial in ((TEACHER, teacher), (STUDENT, student)):
        local = client.download_artifacts(trial.run_id or "", MODEL_FILE, str(workdir / role))
        policies[role] = _policy(Path(local), table)
    fig = Figure(figsize=(9.0, 3.0 * len(rows) + 0.4), layout="constrained")
    axes = fig.subplots(len(rows), 3, squeeze=False)
    for r, i in enumerate(rows):
        depth = np.array(table.depth[i], dtype=np.float32)  # a writable copy: torch warns on read-only arrays
        axes[r][0].imshow(depth, cmap="gray")
        axes[r][0].set_title(f"heightmap {table.scene_id[i]}", fontsize=8)
        for c, role in enumerate((TEACHER, STUDENT), start=1):
            policy = policies[role]
            probs = policy.scores(depth)
            grasp = policy(Observation(depth_m=depth, rgb=None, workspace=table.workspace))
            ax = axes[r][c]
            ax.imshow(probs.max(0), cmap="viridis")
            for strip in grasp_strips_px(grasp, table.workspace):
                ax.plot(strip[:, 0] - 0.5, strip[:, 1] - 0.5, color="#ff3030", linewidth=1.2)
            ax.set_title(f"{role}: p_max={probs.max():.3g}, H={_entropy(probs):.2f} nats", fontsize=8)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{teacher.name} vs {student.name}", fontsize=9)
    caption = (f"Best-angle probability of the deployment policy (Softmax3D over {policies[TEACHER].n_angles_deploy} "
               f"angles and the graspable pixels), each map on its own colour scale; red: the chosen grasp. "
               f"Scenes from run {data_run.run_id} ({data_run.name}), human-labelled validation scenes where there are enough.")  # fmt: skip
    return Rendered(TITLE, to_png(fig), caption)

"""Side-by-side affordance maps of a teacher and its student on the same validation scenes, drawn from
the arrays a maps step logged: the report runs no model and never imports ``grasping``.

A stage whose step declares the role ``affordance_maps`` in its result (``grasping.studies:
affordance_maps``) logs ``affordance_maps/maps.npz``: the scenes' heightmaps and, per model, the best
angle's probability at each pixel under the deployment policy, its largest probability, its entropy and
the chosen grasp's strips (the file's layout is described in that step's module). The figure shows them
as they are, each map on its own colour scale. A sweep without such a stage, or whose maps runs predate
the artifact, gets a note that says so and how to get the maps.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
from ablations.trialrecord import TrialRecord
from matplotlib.figure import Figure
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from dashboards.aggregate import Missing
from dashboards.collect import MAPS, SweepData
from dashboards.figures import Rendered, to_png

MAPS_FILE = "affordance_maps/maps.npz"
"""Where a maps step logs its arrays (``grasping.affordance_maps.MAPS_FILE``; the boundary test checks
the two agree)."""
MAPS_STEP = "grasping.studies:affordance_maps"
TITLE = "Affordance maps: teacher vs student on the same scenes"
NOT_LOGGED = "no affordance maps logged"


def _logged(client: MlflowClient, run_id: str) -> bool:
    folder = MAPS_FILE.rpartition("/")[0]
    try:
        return any(a.path == MAPS_FILE for a in client.list_artifacts(run_id, folder))
    except MlflowException:  # a store that refuses to list a folder the run never logged
        return False


def maps_run(data: SweepData, client: MlflowClient) -> TrialRecord | Missing:
    """The first finished maps run (plan order) that logged ``MAPS_FILE``, or why there is none."""
    runs = [t for t in data.of_role(MAPS) if t.run_id]
    if not runs:
        return Missing(
            f"{NOT_LOGGED} (the sweep has no finished stage of step {MAPS_STEP}, as sweeps that "
            f"predate it have none): add one (needs data, teacher, student; see "
            f"experiments/quickstart.yaml) and run the sweep again: it reuses every finished trial "
            f"and only makes the maps"
        )
    for trial in runs:
        if _logged(client, trial.run_id or ""):
            return trial
    return Missing(
        f"{NOT_LOGGED} (run {runs[0].run_id} of stage {runs[0].stage} has no {MAPS_FILE}: it predates that artifact)"
    )


def read_maps(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(meta, arrays) of a maps file; ``ValueError`` if it lacks what the figure draws."""
    with np.load(io.BytesIO(Path(path).read_bytes()), allow_pickle=False) as stored:
        arrays = {name: stored[name] for name in stored.files}
    if "meta" not in arrays or "depth" not in arrays:
        raise ValueError(f"{MAPS_FILE}: no meta or depth array (it has {', '.join(sorted(arrays)) or 'none'})")
    meta = json.loads(str(arrays.pop("meta")))
    for i in range(len(meta.get("models", []))):
        for part in ("best", "p_max", "entropy", "strips"):
            if f"model{i}_{part}" not in arrays:
                raise ValueError(f"{MAPS_FILE}: model {i} has no {part} array")
    return meta, arrays


def affordance_figure(data: SweepData, *, workdir: Path, scenes: int = 3) -> Rendered | Missing:
    """Heightmap | each model's map for up to ``scenes`` scenes, or what is missing to draw them."""
    client = MlflowClient(tracking_uri=data.tracking_uri)
    trial = maps_run(data, client)
    if isinstance(trial, Missing):
        return trial
    local = client.download_artifacts(trial.run_id or "", MAPS_FILE, str(workdir))
    meta, arrays = read_maps(Path(local))
    models = meta.get("models", [])
    depth = arrays["depth"]
    count = min(scenes, len(depth))
    if not models or count == 0:
        return Missing(f"the maps of run {trial.run_id} hold no models or no scenes")
    scene_ids = meta.get("scene_ids", [""] * len(depth))
    fig = Figure(figsize=(3.0 * (1 + len(models)), 3.0 * count + 0.4), layout="constrained")
    axes = fig.subplots(count, 1 + len(models), squeeze=False)
    for r in range(count):
        axes[r][0].imshow(depth[r], cmap="gray")
        axes[r][0].set_title(f"heightmap {scene_ids[r]}", fontsize=8)
        for c, model in enumerate(models, start=1):
            ax = axes[r][c]
            ax.imshow(arrays[f"model{c - 1}_best"][r], cmap="viridis")
            for strip in arrays[f"model{c - 1}_strips"][r]:
                ax.plot(strip[:, 0] - 0.5, strip[:, 1] - 0.5, color="#ff3030", linewidth=1.2)
            p_max, entropy = arrays[f"model{c - 1}_p_max"][r], arrays[f"model{c - 1}_entropy"][r]
            ax.set_title(
                f"{model.get('role') or model.get('stage')}: p_max={p_max:.3g}, H={entropy:.2f} nats", fontsize=8
            )
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(" vs ".join(str(m.get("name") or m.get("stage")) for m in models), fontsize=9)
    caption = (
        f"Best-angle probability of the deployment policy (Softmax3D over {meta.get('n_angles_deploy', '?')} "
        f"angles and the graspable pixels), each map on its own colour scale; red: the chosen grasp. "
        f"Human-labelled validation scenes of {meta.get('data') or 'the dataset'} where there are enough; "
        f"drawn from the arrays run {trial.run_id} ({trial.name}) logged."
    )
    return Rendered(TITLE, to_png(fig), caption)

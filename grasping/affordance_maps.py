"""The ``affordance_maps`` step: what the models of a lineage (a teacher and its student) see on the same
scenes, logged as arrays that the report draws without running a model.

For each model stage it needs, the model's ``model/model.pt`` is wrapped in the deployment policy
(``grasping.policy.GraspPolicy``: Softmax3D over the deployed angles and the graspable pixels) and run on
a few validation scenes of the dataset both were trained from. Per scene and model it keeps the best
angle's probability at each pixel, the largest probability, the entropy of the whole distribution and
the strips of the chosen grasp in image coordinates. The student is expected to be far more peaked (the
paper's confidence result).

The artifact ``affordance_maps/maps.npz`` (``MAPS_FILE``) holds, for ``S`` scenes of ``H x W`` pixels:

- ``meta``: a JSON string: ``models`` (one ``{"stage", "name", "role"}`` per model, in column order),
  ``n_angles_deploy``, ``data`` (the dataset trial's name) and ``scene_ids``;
- ``depth``: ``(S, H, W)`` float32 heightmaps (metres above the table);
- per model ``i``: ``model{i}_best`` ``(S, H, W)`` float32, ``model{i}_p_max`` and ``model{i}_entropy``
  ``(S,)`` float64 (nats), ``model{i}_strips`` ``(S, 3, 2, 2)`` float64 (the closing stroke and the two
  finger pads, each two (x = col, y = row) points).

It is a step of its own, not part of the training steps, so that adding it to a study leaves every
trial key of the study as it was: a sweep run before it existed gets its maps by running again (every
finished trial is reused, only the maps are made).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from grasping.context import StepContext
from grasping.data import GraspTable, read_dataset
from grasping.learning.persist import load_model
from grasping.policy import GraspPolicy
from grasping.step_base import MODEL_FILE, begin, reads
from grasping.types import Observation
from grasping.viz import grasp_strips_px

MAPS_FILE = "affordance_maps/maps.npz"
"""The artifact path of the maps (the report reads it)."""
ROLE = "affordance_maps"
"""The role the step declares in its result, so the report finds its runs whatever the stage is called."""
DEFAULT_MODELS = ("teacher", "student")


def pick_scenes(table: GraspTable, *, val_scenes: list[str], count: int) -> list[int]:
    """Rows of up to ``count`` scenes (each scene's first row), human-labelled validation scenes where
    there are enough, spread over the pool: neighbouring scenes of one bin-clearing epoch look alike."""
    first: dict[str, int] = {}
    for i, sid in enumerate(table.scene_id):
        first.setdefault(str(sid), i)
    val = set(val_scenes)
    preferred = [i for sid, i in first.items() if sid in val and table.source[i] == "human"]
    pool = preferred if len(preferred) >= count else list(first.values())
    if not pool or count < 1:
        return []
    picks = np.unique(np.linspace(0, len(pool) - 1, num=min(count, len(pool))).round().astype(int))
    return [pool[k] for k in picks]


def _entropy(p: np.ndarray) -> float:
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def model_maps(policy: GraspPolicy, depths: np.ndarray) -> dict[str, np.ndarray]:
    """One model's maps on ``depths`` ``(S, H, W)``: ``best``, ``p_max``, ``entropy`` and ``strips``."""
    best, p_max, entropy, strips = [], [], [], []
    for depth in depths:
        probs = policy.scores(depth)
        grasp = policy(Observation(depth_m=depth, rgb=None, workspace=policy.workspace))
        best.append(probs.max(0).astype(np.float32))
        p_max.append(float(probs.max()))
        entropy.append(_entropy(probs))
        strips.append(np.stack(grasp_strips_px(grasp, policy.workspace)))
    return {"best": np.stack(best), "p_max": np.array(p_max), "entropy": np.array(entropy), "strips": np.stack(strips)}


@reads("n_angles_deploy")
def affordance_maps(ctx: StepContext, *, models: list[str] | None = None, scenes: int = 3) -> dict[str, Any]:
    """Maps of the model stages ``models`` (default teacher and student, which the stage ``needs``, with
    ``data``) on ``scenes`` validation scenes of the data stage, logged as ``MAPS_FILE``."""
    scale = begin(ctx)
    stages = list(DEFAULT_MODELS if models is None else models)
    if not stages or not all(isinstance(s, str) and s for s in stages):
        raise ValueError(f"affordance_maps models={models!r}: must be a non-empty list of stage names")
    if isinstance(scenes, bool) or not isinstance(scenes, int) or not 1 <= scenes <= 32:
        raise ValueError(f"affordance_maps scenes={scenes!r}: must be an integer in [1, 32]")
    data = ctx.upstream("data")
    table = read_dataset(data.artifact("dataset"), load_rgb=False)
    splits = json.loads(data.artifact("splits.json").read_text())
    rows = pick_scenes(table, val_scenes=list(splits.get("val", [])), count=scenes)
    if not rows:
        raise ValueError(f"affordance_maps: the dataset of {data.name or 'the data stage'} has no scenes")
    # A writable float32 copy: torch warns on read-only arrays.
    depths = np.stack([np.array(table.depth[i], dtype=np.float32) for i in rows])
    arrays: dict[str, np.ndarray] = {"depth": depths}
    described, result = [], {}
    for i, stage in enumerate(stages):
        upstream = ctx.upstream(stage)
        model = load_model(upstream.artifact(MODEL_FILE))
        policy = GraspPolicy(
            model, workspace=table.workspace, n_angles_deploy=scale.n_angles_deploy, n_angles_model=table.n_angles
        )
        maps = model_maps(policy, depths)
        arrays.update({f"model{i}_{k}": v for k, v in maps.items()})
        described.append({"stage": stage, "name": upstream.name, "role": str(model.meta.get("role", stage))})
        result[f"{stage}_map_entropy"] = float(maps["entropy"].mean())
        result[f"{stage}_map_p_max"] = float(maps["p_max"].mean())
    scene_ids = [str(table.scene_id[i]) for i in rows]
    meta = {"models": described, "n_angles_deploy": scale.n_angles_deploy, "data": data.name, "scene_ids": scene_ids}
    out = ctx.workdir / MAPS_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, meta=np.array(json.dumps(meta)), **arrays)
    ctx.log_artifact(out, MAPS_FILE.rpartition("/")[0])
    ctx.log_metrics(result)
    return {"role": ROLE, "models": stages, "n_scenes": len(rows), **result}

"""What a trained grasp network says about itself as an MLflow model: its signature and the metadata a
loader needs.

A training step logs each network twice: the ``grasping.learning.persist`` file at ``model/model.pt``,
which every reader of the project loads (``weights_only``: opening it runs no code), and an MLflow
pytorch model through ``ctx.log_model`` (what MLflow's UI, registry and ``mlflow.pytorch.load_model``
see). The MLflow model's metadata names the file and its loader, and carries the ``NetConfig`` and the
file's ``meta`` (role, scale...), so a registered version leads back to everything the project reads.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import torch

from grasping.context import StepContext
from grasping.learning.persist import FORMAT, VERSION
from grasping.step_base import MODEL_FILE

LOADER = "grasping.learning.persist:load_model"


def signature() -> dict[str, list[dict[str, Any]]]:
    """``forward(depth, angle_indices)``: depth (B, 1, H, W) float32 metres above the table, angle indices
    (B, K) int64 of an ``n_angles`` grid -> raw scores (B, K, H, W) float32; any image size. Plain data
    (name, dtype, shape; -1 any size): the platform turns it into MLflow's signature (the science imports
    no mlflow)."""
    return {
        "inputs": [
            {"name": "depth", "dtype": "float32", "shape": [-1, 1, -1, -1]},
            {"name": "angle_indices", "dtype": "int64", "shape": [-1, -1]},
        ],
        "outputs": [{"name": "scores", "dtype": "float32", "shape": [-1, -1, -1, -1]}],
    }


def metadata(model: torch.nn.Module, *, meta: dict[str, Any]) -> dict[str, Any]:
    """The MLmodel metadata of a network: the project's file and loader, its config and ``meta`` (JSON-safe)."""
    config = getattr(model, "config", None)
    card = {
        "grasping_format": FORMAT,
        "grasping_version": VERSION,
        "model_file": MODEL_FILE,
        "loader": LOADER,
        "net_config": config.to_dict() if config is not None else None,
        "meta": meta,
    }
    return json.loads(json.dumps(card, default=str))  # YAML-safe: plain dicts, lists and scalars


def log_network(ctx: StepContext, model: torch.nn.Module, *, role: str, meta: dict[str, Any]) -> str:
    """Log ``model`` as the MLflow model ``role`` of the trial's run (a CPU copy in eval mode); its URI."""
    copied = copy.deepcopy(model).cpu().eval()
    return ctx.log_model(copied, name=role, signature=signature(), metadata=metadata(model, meta=meta))

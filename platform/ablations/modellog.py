"""A torch model logged to a trial's run (``ctx.log_model`` of ``ablations.context``), and its signature
written as plain data (``tensor_signature``), so that a step describes its tensors without importing mlflow.

The run is tagged with the model's URI (``ablations.registry.TAG_MODEL``): the driver registers the model
as ``<study>-<stage>@<alias>`` when the sweep ends. mlflow's pytorch flavour and torch are imported only
when a model is logged: most steps log none and do not pay for them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mlflow import MlflowClient

from ablations.registry import TAG_MODEL

__all__ = ["log_torch_model", "tensor_signature"]


def log_torch_model(*, client: MlflowClient, run_id: str, model: Any, name: str, **kwargs: Any) -> str:
    """Log ``model`` to ``run_id`` (``mlflow.pytorch.log_model(..., name=name)``) and tag the run with its
    URI; returns the URI.

    ``pip_requirements`` defaults to this torch version: inferring them would load the model again in a
    subprocess, seconds per model on a small machine. Without an ``input_example`` the model is pickled
    (MLflow's traced ``pt2`` format needs one to trace ``forward``); a ``signature`` is MLflow's, or plain
    data (``tensor_signature``).
    """
    import mlflow.pytorch
    import torch

    kwargs.setdefault("pip_requirements", [f"torch=={torch.__version__.split('+')[0]}"])
    if isinstance(kwargs.get("signature"), Mapping):
        kwargs["signature"] = tensor_signature(kwargs["signature"])
    if kwargs.get("input_example") is None:
        kwargs.setdefault("serialization_format", "pickle")
    info = mlflow.pytorch.log_model(model, name=name, run_id=run_id, **kwargs)
    client.set_tag(run_id, TAG_MODEL, str(info.model_uri))
    return str(info.model_uri)


def tensor_signature(spec: Mapping[str, Any]) -> Any:
    """MLflow's signature from plain data: ``{"inputs": [{"name", "dtype", "shape"}, ...], "outputs": [...]}``
    (a step describes its tensors without importing mlflow)."""
    import numpy as np
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Schema, TensorSpec

    def schema(specs: Any) -> Schema:
        return Schema([TensorSpec(np.dtype(s["dtype"]), tuple(s["shape"]), s.get("name")) for s in specs])

    return ModelSignature(inputs=schema(spec["inputs"]), outputs=schema(spec["outputs"]) if "outputs" in spec else None)

"""Model files that describe themselves: weights plus the NetConfig that rebuilds the network.

A file is a plain ``torch.save`` of a dict of tensors and primitives, loaded with
``weights_only=True``, so opening a model file never runs code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from grasping.learning.config import NetConfig
from grasping.nets.rotation import RotationNet

FORMAT = "grasping-student/rotation-net"
VERSION = 1


def save_model(
    model: RotationNet, path: Path | str, *, config: NetConfig | None = None, meta: dict[str, Any] | None = None
) -> Path:
    """Write ``model`` with ``config`` (default: the config it was built from) and optional JSON-able
    ``meta`` (role, seed, metrics...). Returns the path."""
    config = config if config is not None else getattr(model, "config", None)
    if not isinstance(config, NetConfig):
        raise ValueError(f"save_model: need the NetConfig of the model (got {config!r})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "net_config": config.to_dict(),
        "meta": dict(meta or {}),
        "state_dict": state,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_model_file(path: Path | str) -> dict[str, Any]:
    """The raw payload of a model file, checked for format and version."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_model: no model file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: say which
        raise ValueError(f"load_model: {path} is not a readable model file ({exc.__class__.__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"load_model: {path} is not a {FORMAT} file")
    if payload.get("version") != VERSION:
        raise ValueError(f"load_model: {path} has version {payload.get('version')!r}; this code reads {VERSION}")
    return payload


def load_model(path: Path | str, *, device: str | torch.device = "cpu") -> RotationNet:
    """Rebuild the network from its embedded config, load its weights, return it in eval mode.
    The file's ``meta`` dict is attached as ``model.meta``."""
    payload = read_model_file(path)
    config = NetConfig.from_dict(payload["net_config"])
    model = RotationNet.from_config(config)
    model.load_state_dict(payload["state_dict"])
    model.meta = payload.get("meta", {})
    return model.to(device).eval()

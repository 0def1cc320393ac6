"""Batched inference for evaluation actors: many cells' heightmaps scored in one backbone call.

On a GPU node the evaluation's pybullet actors need not each hold the models: they send their
observations to one inference service (``StepContext.serve``), which runs ``BatchScorer`` on whatever
requests are waiting, grouped by model, in one batched call per model. ``RemotePolicy`` is the
``Policy`` an actor then uses: the same grasp as a local ``GraspPolicy`` (same network, same angles,
same margins, same argmax), computed elsewhere.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from grasping.geometry import AngleGrid, Workspace
from grasping.policy import _activate
from grasping.types import Grasp, Observation


class BatchScorer:
    """``scorer([(model, depth), ...]) -> [Grasp, ...]``: argmax grasps on the deployed angles."""

    def __init__(
        self,
        *,
        models: Mapping[str, bytes],
        workspace: Workspace,
        n_angles: int = 64,
        n_angles_deploy: int = 16,
        device: str | None = None,
        max_images: int = 256,
    ) -> None:
        from grasping.evaluation import _load_bytes

        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.models = {name: _load_bytes(blob).to(self.device).eval() for name, blob in models.items()}
        self.workspace, self.n_angles, self.n_angles_deploy = workspace, n_angles, n_angles_deploy
        self.indices = AngleGrid(n_angles).subgrid(n_angles_deploy)
        self.max_images = max_images
        """Images (scenes x angles) per backbone call: the batch is split to stay within memory."""
        self._banned = torch.from_numpy(~workspace.graspable_mask()).to(self.device)

    def __call__(self, requests: Sequence[tuple[str, np.ndarray]]) -> list[Grasp]:
        out: list[Grasp | None] = [None] * len(requests)
        by_model: dict[str, list[int]] = {}
        for i, (name, _) in enumerate(requests):
            if name not in self.models:
                raise ValueError(f"BatchScorer: no model {name!r}; it holds {sorted(self.models)}")
            by_model.setdefault(name, []).append(i)
        per_call = max(1, self.max_images // len(self.indices))
        for name, rows in by_model.items():
            for start in range(0, len(rows), per_call):
                part = rows[start : start + per_call]
                depth = np.stack([np.asarray(requests[i][1], np.float32) for i in part])[:, None]
                with torch.inference_mode():
                    x = torch.from_numpy(depth).to(self.device)
                    angles = torch.tensor([self.indices] * len(part), dtype=torch.int64, device=self.device)
                    raw = self.models[name](x, angles, self.n_angles).float().masked_fill(self._banned, float("-inf"))
                    scores = _activate(raw, "softmax").cpu().numpy()
                for i, s in zip(part, scores):
                    k, r, c = np.unravel_index(int(np.argmax(s)), s.shape)
                    out[i] = Grasp(
                        row=int(r),
                        col=int(c),
                        angle_index=int(k),
                        n_angles=self.n_angles_deploy,
                        score=float(s[k, r, c]),
                    )
        return out  # type: ignore[return-value]


class RemotePolicy:
    """The ``Policy`` of one model whose grasps a service computes: ``served([(model, depth)])``."""

    def __init__(self, served: Callable[[list], list], *, model: str, workspace: Workspace) -> None:
        self.served, self.model, self.workspace = served, model, workspace

    def __call__(self, obs: Observation) -> Grasp:
        if obs.workspace.size_px != self.workspace.size_px:
            raise ValueError(
                f"RemotePolicy: observation is {obs.workspace.size_px} px, the policy's {self.workspace.size_px} px"
            )
        return self.served([(self.model, obs.depth_m)])[0]

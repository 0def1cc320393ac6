"""The deployment policy: score 16 angles, ignore the margins, take the argmax.

As in the paper's real and simulated evaluation: the model (trained on a 64-angle grid) scores the
16-angle subgrid (every 4th index) in one wrapper call, grasps in the 6 cm band along the workspace's
edges are excluded, and the best (row, col, angle) is the grasp. The policy is the same for the
pybullet cell and the real one (``grasping.types.Policy``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from grasping.geometry import AngleGrid, Workspace
from grasping.types import Grasp, Observation

SCORES = ("softmax", "sigmoid", "raw")


def _device_of(model: nn.Module) -> torch.device:
    param = next(model.parameters(), None)
    return param.device if param is not None else torch.device("cpu")


def _activate(scores: torch.Tensor, activation: str) -> torch.Tensor:
    if activation == "softmax":
        flat = scores.reshape(scores.shape[0], -1)
        return torch.softmax(flat, 1).reshape(scores.shape)
    if activation == "sigmoid":
        return torch.sigmoid(scores)
    if activation == "raw":
        return scores
    raise ValueError(f"activation={activation!r}: must be one of {', '.join(SCORES)}")


class GraspPolicy:
    """``Observation -> Grasp`` on the ``n_angles_deploy`` grid, with the score of the chosen grasp.

    ``score``: ``softmax`` (teacher/student: the grasp's probability under Softmax3D over the deployed
    angles and the graspable pixels), ``sigmoid`` (a proxy: its success probability) or ``raw``.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        workspace: Workspace,
        n_angles_deploy: int = 16,
        n_angles_model: int = 64,
        score: str = "softmax",
        chunk_size: int | None = None,
    ) -> None:
        """``chunk_size``: deployed angles per wrapper call (None: all of them in one call); on a CPU at
        high resolution smaller calls are faster (``deploy_chunk``), and at 1 it is the per-angle loop."""
        if score not in SCORES:
            raise ValueError(f"GraspPolicy: score={score!r} must be one of {', '.join(SCORES)}")
        if n_angles_deploy < 1 or n_angles_model % n_angles_deploy:
            raise ValueError(
                f"GraspPolicy: n_angles_deploy={n_angles_deploy} must divide n_angles_model={n_angles_model}"
            )
        self.model = model.eval()
        self.workspace = workspace
        self.n_angles_deploy = n_angles_deploy
        self.n_angles_model = n_angles_model
        self.score = score
        if chunk_size is not None and (
            isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1
        ):
            raise ValueError(f"GraspPolicy: chunk_size={chunk_size!r} must be None or an integer >= 1")
        self.chunk_size = chunk_size
        self.model_indices = AngleGrid(n_angles_model).subgrid(n_angles_deploy)
        """Model-grid index of each deployed angle index (deployed j is model j * 64 / 16)."""
        self._device = _device_of(model)
        self._angles = torch.tensor([self.model_indices], dtype=torch.int64, device=self._device)
        self._banned = torch.from_numpy(~workspace.graspable_mask()).to(self._device)

    def scores(self, depth_m: np.ndarray) -> np.ndarray:
        """(n_angles_deploy, H, W) scores (``score`` activation), margins set to -inf (0 for softmax)."""
        side = self.workspace.size_px
        depth = np.asarray(depth_m, dtype=np.float32)
        if depth.shape != (side, side):
            raise ValueError(f"GraspPolicy: depth_m has shape {depth.shape}, the workspace is {side}x{side} px")
        if not np.isfinite(depth).all():
            raise ValueError("GraspPolicy: depth_m contains NaN or inf; the loader must fill holes")
        with torch.inference_mode():
            x = torch.from_numpy(depth).to(self._device)[None, None]
            if self.chunk_size is None:
                raw = self.model(x, self._angles, self.n_angles_model)
            else:  # whole wrapper calls of a few angles each: at chunk 1 exactly the per-angle loop
                c = self.chunk_size
                raw = torch.cat(
                    [
                        self.model(x, self._angles[:, i : i + c], self.n_angles_model)
                        for i in range(0, self._angles.shape[1], c)
                    ],
                    dim=1,
                )
            raw = raw.float().masked_fill(self._banned, float("-inf"))
            return _activate(raw, self.score)[0].cpu().numpy()

    def __call__(self, obs: Observation) -> Grasp:
        if obs.workspace.size_px != self.workspace.size_px:
            raise ValueError(
                f"GraspPolicy: observation workspace is {obs.workspace.size_px} px, "
                f"the policy's {self.workspace.size_px} px"
            )
        scores = self.scores(obs.depth_m)
        k, row, col = np.unravel_index(int(np.argmax(scores)), scores.shape)
        return Grasp(
            row=int(row),
            col=int(col),
            angle_index=int(k),
            n_angles=self.n_angles_deploy,
            score=float(scores[k, row, col]),
        )


def affordance_maps(
    model: nn.Module, depth: np.ndarray, angles: Sequence[int], *, n_angles: int = 64, activation: str = "raw"
) -> np.ndarray:
    """The model's (K, H, W) maps of one scene ``depth`` (H, W) metres at ``angles`` (indices of an
    ``n_angles`` grid), for visualisation; ``activation``: ``raw``, ``sigmoid`` or ``softmax`` (over all K)."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"affordance_maps: depth must be (H, W), got shape {depth.shape}")
    grid = AngleGrid(n_angles)
    index = torch.tensor([[grid.check(int(a)) for a in angles]], dtype=torch.int64)
    if index.shape[1] == 0:
        raise ValueError("affordance_maps: angles is empty")
    device = _device_of(model)
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            raw = model(torch.from_numpy(depth).to(device)[None, None], index.to(device), n_angles).float()
            return _activate(raw, activation)[0].cpu().numpy()
    finally:
        model.train(was_training)


CPU_CHUNK_FROM_PX = 128
"""On a CPU, heightmaps from this side up are scored a few angles per backbone call (see ``deploy_chunk``)."""
CPU_CHUNK = 1
"""Deployed angles per backbone call on a CPU at high resolution (benchmarks/sim_eval_throughput.py)."""


def deploy_chunk(*, device: str, image_px: int) -> int | None:
    """Deployed angles per backbone call for ``device`` (``cpu``, ``cuda``) at ``image_px`` heightmaps.

    One call of all 16 angles is fastest on a GPU and on a CPU at small images; on a CPU at the paper's
    338 px a 16-image batch of 480 px padded inputs runs out of cache, and smaller calls win (measured
    by ``benchmarks/sim_eval_throughput.py``: ``paper_ms_wrapper`` against ``paper_ms_loop``)."""
    if device == "cpu" and image_px >= CPU_CHUNK_FROM_PX:
        return CPU_CHUNK
    return None

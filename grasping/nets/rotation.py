"""The rotation wrapper: a fixed-angle backbone ``g`` made into a scorer of every grasp angle.

``f(x)(r, c, phi) = Rot_{+phi}(g(Rot_{-phi}(x)))(r, c)``, where ``Rot_a`` turns an image
counter-clockwise by ``a`` as displayed (``grasping.geometry``'s convention). ``g`` scores grasps whose
fingers close along the column axis (phi = 0); turning the scene by ``-phi`` brings a grasp at ``phi``
to that pose, and turning the score map back by ``+phi`` puts each score at its scene pixel.

As in the released code: pad to the rotated diagonal rounded up to a multiple of 32, rotate with
``affine_grid`` + ``grid_sample`` (``align_corners=True``, zero padding, nearest by default), run the
backbone, rotate back, crop. Padding is 0 m (the table) and, while training, Gaussian noise so the net
cannot learn the rotation border. Unlike the released code (one backbone call per angle in a Python
loop), every requested angle of every sample goes through the backbone in one batch of B*K images.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grasping.learning.config import NetConfig
from grasping.nets.backbones import build_backbone


def padded_side(height: int, width: int, multiple: int = 32) -> int:
    """Side of the square that holds the image under any rotation, rounded up to ``multiple``."""
    return int(math.ceil(math.hypot(height, width) / multiple)) * multiple


def rotation_theta(angles_rad: Tensor) -> Tensor:
    """``affine_grid`` matrices (N, 2, 3) that turn square images counter-clockwise (as displayed).

    ``affine_grid`` maps output coordinates (x = column, y = row, pointing down) to input ones, so it
    needs the inverse of the rotation that moves content: ``[[cos, -sin], [sin, cos]]``.
    """
    cos, sin = torch.cos(angles_rad), torch.sin(angles_rad)
    zero = torch.zeros_like(cos)
    return torch.stack([torch.stack([cos, -sin, zero], -1), torch.stack([sin, cos, zero], -1)], -2)


def rotate_images(images: Tensor, angles_rad: Tensor, *, mode: str = "nearest") -> Tensor:
    """Turn each square image (N, C, S, S) counter-clockwise by its angle about the image centre."""
    if images.shape[-1] != images.shape[-2]:
        raise ValueError(f"rotate_images: images must be square, got {tuple(images.shape)}")
    theta = rotation_theta(angles_rad.to(images.dtype))
    grid = F.affine_grid(theta, list(images.shape), align_corners=True)
    return F.grid_sample(images, grid, mode=mode, padding_mode="zeros", align_corners=True)


class RotationNet(nn.Module):
    """Scores (B, K, H, W) for any K angle indices per sample, through one backbone call of B*K images."""

    def __init__(
        self,
        backbone: nn.Module,
        *,
        depth_mean_m: float = 0.01,
        depth_std_m: float = 0.02,
        pad_noise_m: float = 0.01,
        interpolation: str = "nearest",
        config: NetConfig | None = None,
    ) -> None:
        super().__init__()
        if not depth_std_m > 0:
            raise ValueError(f"RotationNet: depth_std_m={depth_std_m} must be positive")
        if interpolation not in ("nearest", "bilinear"):
            raise ValueError(f"RotationNet: interpolation={interpolation!r} must be nearest or bilinear")
        self.backbone = backbone
        self.depth_mean_m = float(depth_mean_m)
        self.depth_std_m = float(depth_std_m)
        self.pad_noise_m = float(pad_noise_m)
        self.interpolation = interpolation
        self.config = config
        """The NetConfig this net was built from (None for a hand-made backbone); persisted with it."""

    @classmethod
    def from_config(cls, config: NetConfig) -> RotationNet:
        return cls(
            build_backbone(config),
            depth_mean_m=config.depth_mean_m,
            depth_std_m=config.depth_std_m,
            pad_noise_m=config.pad_noise_m,
            interpolation=config.interpolation,
            config=config,
        )

    def forward(
        self, depth: Tensor, angle_indices: Tensor, n_angles: int = 64, *, chunk_size: int | None = None
    ) -> Tensor:
        """Raw scores (B, K, H, W): ``[b, j]`` is the map for angle ``angle_indices[b, j]`` of an
        ``n_angles`` grid. ``depth`` is (B, 1, H, W) in metres above the table (not normalised).

        ``chunk_size`` caps the images per backbone call (inference memory); in training mode it would
        change batch-norm statistics, so leave it None there.
        """
        if depth.ndim != 4 or depth.shape[1] != 1:
            raise ValueError(f"RotationNet: depth must be (B, 1, H, W), got {tuple(depth.shape)}")
        if angle_indices.ndim != 2 or angle_indices.shape[0] != depth.shape[0]:
            raise ValueError(
                f"RotationNet: angle_indices must be (B, K) with B={depth.shape[0]}, got {tuple(angle_indices.shape)}"
            )
        if angle_indices.dtype not in (torch.int64, torch.int32):
            raise ValueError(f"RotationNet: angle_indices must be an integer tensor, got {angle_indices.dtype}")
        if angle_indices.numel() and (int(angle_indices.min()) < 0 or int(angle_indices.max()) >= n_angles):
            raise ValueError(
                f"RotationNet: angle_indices must lie in [0, {n_angles - 1}], "
                f"got [{int(angle_indices.min())}, {int(angle_indices.max())}]"
            )
        batch, _, height, width = depth.shape
        k = angle_indices.shape[1]
        side = padded_side(height, width)
        top, left = (side - height) // 2, (side - width) // 2
        noisy = self.training and self.pad_noise_m > 0

        # Raw metres padded with 0 m, the table; a ones channel rides along to mark real pixels.
        channels = [depth, torch.ones_like(depth)] if noisy else [depth]
        x = F.pad(torch.cat(channels, 1), (left, side - width - left, top, side - height - top))
        x = x.unsqueeze(1).expand(batch, k, x.shape[1], side, side).reshape(batch * k, x.shape[1], side, side)
        phi = angle_indices.reshape(-1).to(depth.dtype) * (math.pi / n_angles)

        x = rotate_images(x, -phi, mode=self.interpolation)
        if noisy:
            x = x[:, :1] + (1 - x[:, 1:]) * torch.randn_like(x[:, :1]) * self.pad_noise_m
        x = (x - self.depth_mean_m) / self.depth_std_m

        if chunk_size is None or chunk_size >= x.shape[0]:
            scores = self.backbone(x)
        else:
            scores = torch.cat([self.backbone(part) for part in torch.split(x, chunk_size)])
        scores = rotate_images(scores, phi, mode=self.interpolation)
        scores = scores[:, 0, top : top + height, left : left + width]
        return scores.reshape(batch, k, height, width)

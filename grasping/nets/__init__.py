"""Networks: smp backbones and the rotation wrapper that makes them score every grasp angle.

Only ``nn.Module``s and their builders live here; losses, labels and loops are in ``grasping.learning``.
"""

from grasping.nets.backbones import build_backbone, count_parameters
from grasping.nets.rotation import RotationNet, padded_side, rotate_images, rotation_theta

__all__ = ["RotationNet", "build_backbone", "count_parameters", "padded_side", "rotate_images", "rotation_theta"]

"""Network and training configurations, with the named presets ``smoke``, ``cpu`` and ``paper``.

Image size is not part of either config: it comes from the data, and every network here is fully
convolutional (the rotation wrapper pads any H x W to a multiple of 32).

Two roles share these classes: ``grasp`` (teacher and student: FPN, Softmax3D, batch 8) and ``proxy``
(the affordance network: U-Net, per-pixel sigmoid, batch 16). ``preset(name, role=...)`` picks both.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

PRESETS = ("smoke", "cpu", "paper")
ROLES = ("grasp", "proxy")
ARCHITECTURES = ("fpn", "unet")
INTERPOLATIONS = ("nearest", "bilinear")
OPTIMIZERS = ("adam", "adamw")


def _check_choice(cls: str, name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{cls}.{name}={value!r}: must be one of {', '.join(allowed)}")


def _check_preset(cls: str, name: str, role: str) -> None:
    if name not in PRESETS:
        raise ValueError(f"{cls}.preset: unknown preset {name!r}; allowed: {', '.join(PRESETS)}")
    if role not in ROLES:
        raise ValueError(f"{cls}.preset: unknown role {role!r}; allowed: {', '.join(ROLES)}")


@dataclass(frozen=True)
class NetConfig:
    """A rotation-equivariant grasp network: an smp backbone inside the rotation wrapper."""

    architecture: str = "fpn"
    """Backbone family: ``fpn`` (teacher and student in the paper) or ``unet`` (affordance proxy)."""
    encoder_name: str = "resnet50"
    """segmentation-models-pytorch encoder name (``tu-`` prefix for timm encoders)."""
    encoder_depth: int = 5
    """Number of encoder stages, 3..5 (FPN: 5 keeps its head at 1/4 resolution, the cheapest)."""
    decoder_channels: int = 256
    """Widest decoder width: FPN pyramid channels (segmentation head gets half, at least 32) or the
    first U-Net decoder block (halved at each later block, at least 8)."""
    interpolation: str = "nearest"
    """``grid_sample`` mode of both rotations (the released code: nearest)."""
    depth_mean_m: float = 0.01
    """Depth normalisation offset, metres above the table (the paper used its dataset's statistics)."""
    depth_std_m: float = 0.02
    """Depth normalisation scale, metres."""
    pad_noise_m: float = 0.01
    """Std of the Gaussian noise (metres, before normalisation) that fills the rotation padding while
    training, so the net cannot see the rotation border; 0 turns it off. Never applied in eval mode."""

    def __post_init__(self) -> None:
        _check_choice("NetConfig", "architecture", self.architecture, ARCHITECTURES)
        _check_choice("NetConfig", "interpolation", self.interpolation, INTERPOLATIONS)
        if not isinstance(self.encoder_name, str) or not self.encoder_name:
            raise ValueError(f"NetConfig.encoder_name={self.encoder_name!r}: must be a non-empty string")
        if not 3 <= self.encoder_depth <= 5:
            raise ValueError(f"NetConfig.encoder_depth={self.encoder_depth}: must be in [3, 5]")
        if self.decoder_channels < 8:
            raise ValueError(f"NetConfig.decoder_channels={self.decoder_channels}: must be at least 8")
        if self.architecture == "fpn" and self.decoder_channels % 32:
            # FPN's segmentation head uses GroupNorm(32, ...): its width must be a multiple of 32.
            raise ValueError(f"NetConfig.decoder_channels={self.decoder_channels}: an fpn needs a multiple of 32")
        if not self.depth_std_m > 0:
            raise ValueError(f"NetConfig.depth_std_m={self.depth_std_m}: must be positive")
        if not self.pad_noise_m >= 0:
            raise ValueError(f"NetConfig.pad_noise_m={self.pad_noise_m}: must be >= 0")

    @classmethod
    def preset(cls, name: str, *, role: str = "grasp") -> NetConfig:
        """The named preset for ``role`` ``grasp`` (teacher/student) or ``proxy`` (affordance net)."""
        _check_preset("NetConfig", name, role)
        arch = "fpn" if role == "grasp" else "unet"
        if name == "paper":
            return cls(architecture=arch, encoder_name="resnet50", encoder_depth=5, decoder_channels=256)
        if name == "cpu":
            # Sized so the paper's simulated studies (~20 students) fit in about two hours on 2 cores:
            # a ResNet-18 trains at ~16 samples/s at 64 px, this MobileNetV3 at ~40 (one thread each).
            return cls(architecture=arch, encoder_name="tu-mobilenetv3_small_100", encoder_depth=5, decoder_channels=64)
        # smoke: timm's tiny test EfficientNet (~0.15 M parameters); seconds per training on two cores.
        if role == "grasp":
            return cls(architecture="fpn", encoder_name="tu-test_efficientnet", encoder_depth=5, decoder_channels=32)
        return cls(architecture="unet", encoder_name="tu-test_efficientnet", encoder_depth=5, decoder_channels=32)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NetConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"NetConfig: unknown fields {unknown}; allowed: {sorted(known)}")
        return cls(**data)


@dataclass(frozen=True)
class TrainConfig:
    """How a network is trained (the paper: Adam, 1e-3, wd 1e-5, cosine to 2e-6, 30 epochs, batch 8/16)."""

    epochs: int = 30
    """Passes over the training set."""
    min_steps: int = 0
    """At least this many gradient steps: a small training set (a teacher on 1% of the labels) gets the
    epochs that hold them, so it trains at all (0: ``epochs`` alone). Validation still runs ``epochs``
    times, spread evenly over the stretched training and ending at its last epoch, so every model's
    history (and its EMA) has the same number of points."""
    batch_size: int = 8
    """Samples per step (paper: 8 for teacher and student, 16 for the proxy)."""
    lr: float = 1e-3
    """Initial learning rate."""
    min_lr: float = 2e-6
    """Learning rate at the end of the cosine schedule (stepped per batch)."""
    weight_decay: float = 1e-5
    """Weight decay (L2 in Adam, decoupled in AdamW)."""
    optimizer: str = "adam"
    """``adam`` (the paper's text) or ``adamw`` (the released code)."""
    n_angles: int = 64
    """Size of the training angle grid."""
    distant_min_steps: int = 11
    """forward_pair's second angle is at least this many grid steps from the labelled one (released
    code: more than 10 of 64)."""
    distant_wrap: bool = True
    """Measure that distance around the circle of angles (the released code did not wrap)."""
    ban_radius_frac: float = 10 / 338
    """Top-n ban half-width as a fraction of the image side (released code: 10 px at 338 px)."""
    eval_batch_size: int = 16
    """Scenes per batch for validation and pseudo-labelling inference."""
    num_workers: int = 0
    """DataLoader worker processes (0: load in the training process)."""
    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu`` or ``cuda[:i]``."""

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"TrainConfig.epochs={self.epochs}: must be at least 1")
        if self.batch_size < 1:
            raise ValueError(f"TrainConfig.batch_size={self.batch_size}: must be at least 1")
        if isinstance(self.min_steps, bool) or not isinstance(self.min_steps, int) or self.min_steps < 0:
            raise ValueError(f"TrainConfig.min_steps={self.min_steps!r}: must be an integer >= 0")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr={self.lr}: must be positive")
        if not 0 <= self.min_lr <= self.lr:
            raise ValueError(f"TrainConfig.min_lr={self.min_lr}: must be in [0, lr={self.lr}]")
        if not self.weight_decay >= 0:
            raise ValueError(f"TrainConfig.weight_decay={self.weight_decay}: must be >= 0")
        _check_choice("TrainConfig", "optimizer", self.optimizer, OPTIMIZERS)
        if self.n_angles < 2:
            raise ValueError(f"TrainConfig.n_angles={self.n_angles}: must be at least 2")
        max_gap = self.n_angles // 2 if self.distant_wrap else self.n_angles - 1
        if not 1 <= self.distant_min_steps <= max_gap:
            raise ValueError(
                f"TrainConfig.distant_min_steps={self.distant_min_steps}: must be in [1, {max_gap}] "
                f"for n_angles={self.n_angles}, distant_wrap={self.distant_wrap}"
            )
        if not 0 <= self.ban_radius_frac < 0.5:
            raise ValueError(f"TrainConfig.ban_radius_frac={self.ban_radius_frac}: must be in [0, 0.5)")
        if self.eval_batch_size < 1:
            raise ValueError(f"TrainConfig.eval_batch_size={self.eval_batch_size}: must be at least 1")
        if self.num_workers < 0:
            raise ValueError(f"TrainConfig.num_workers={self.num_workers}: must be >= 0")
        if not (self.device in ("auto", "cpu") or self.device.startswith("cuda")):
            raise ValueError(f"TrainConfig.device={self.device!r}: must be auto, cpu or cuda[:i]")

    @classmethod
    def preset(cls, name: str, *, role: str = "grasp") -> TrainConfig:
        """The named preset for ``role`` ``grasp`` (teacher/student) or ``proxy`` (affordance net)."""
        _check_preset("TrainConfig", name, role)
        batch = 8 if role == "grasp" else 16
        if name == "paper":
            return cls(epochs=30, batch_size=batch)
        if name == "cpu":
            # A floor of 300 steps, inside the paper's 60-600 for its teachers at 1-10% of the labels
            # (30 epochs of 2-20 steps); 4 epochs alone gave them 8-80. Teachers train 8 epochs, the proxy
            # 4: by paired picks the all-labels teacher of 8 epochs picks 10.6 points [+7.5, +13.7] better
            # than its 4-epoch twin (experiments/training_epochs.yaml, the rule fixed before it ran). The
            # proxy stays at 4: every teacher is validated by it, so its key is theirs.
            epochs = 8 if role == "grasp" else 4
            return cls(epochs=epochs, batch_size=batch, eval_batch_size=16, min_steps=300 if role == "grasp" else 0)
        return cls(epochs=3, batch_size=batch, eval_batch_size=16)

    def ban_radius_px(self, image_side_px: int) -> int:
        """The top-n ban half-width in pixels for images of this side."""
        return max(1, int(round(self.ban_radius_frac * image_side_px)))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

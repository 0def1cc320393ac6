"""Named scales: one ``Scale`` bundles every part's configuration for ``smoke``, ``cpu`` or ``paper``.

Each part owns its config class and presets (``SimConfig``, ``NetConfig``, ``TrainConfig``,
``AugmentConfig``); this module only composes them, so a step asks for one name and gets a consistent set.
"""

from __future__ import annotations

from dataclasses import dataclass

from grasping.data.augment import AugmentConfig
from grasping.learning.config import NetConfig, TrainConfig
from grasping.sim.config import SimConfig

SCALES = ("smoke", "cpu", "paper")


@dataclass(frozen=True)
class Scale:
    """Everything a study needs to know about one scale."""

    name: str
    """Preset name: ``smoke`` (tests, seconds), ``cpu`` (a 2-core machine), ``paper`` (a GPU)."""
    sim: SimConfig
    """The simulated cell (image resolution, blocks per scene, physics)."""
    grasp_net: NetConfig
    """Teacher and student network."""
    proxy_net: NetConfig
    """Affordance proxy network."""
    grasp_train: TrainConfig
    """Teacher and student training."""
    proxy_train: TrainConfig
    """Affordance proxy training."""
    augment: AugmentConfig
    """Training augmentation (rotation, translation, depth noise)."""
    n_angles: int = 64
    """The training angle grid (paper: 64)."""
    n_angles_deploy: int = 16
    """The deployment angle grid (paper: 16)."""

    def __post_init__(self) -> None:
        if self.name not in SCALES:
            raise ValueError(f"Scale.name={self.name!r}: must be one of {', '.join(SCALES)}")
        if self.n_angles % self.n_angles_deploy:
            raise ValueError(
                f"Scale.n_angles_deploy={self.n_angles_deploy}: must divide n_angles={self.n_angles}"
            )


def scale(name: str) -> Scale:
    """The named scale; an unknown name raises, listing the allowed ones."""
    if name not in SCALES:
        raise ValueError(f"scale {name!r} is unknown; allowed: {', '.join(SCALES)}")
    return Scale(
        name=name,
        sim=SimConfig.preset(name),
        grasp_net=NetConfig.preset(name, role="grasp"),
        proxy_net=NetConfig.preset(name, role="proxy"),
        grasp_train=TrainConfig.preset(name, role="grasp"),
        proxy_train=TrainConfig.preset(name, role="proxy"),
        augment=AugmentConfig.preset(name),
    )

"""Named scales: one ``Scale`` bundles every part's configuration for ``smoke``, ``cpu`` or ``paper``,
and for the variants of one of them that a study measures (``cpu96``: the cpu preset's cell at 96 px).

Each part owns its config class and presets (``SimConfig``, ``NetConfig``, ``TrainConfig``,
``AugmentConfig``); this module only composes them, so a step asks for one name and gets a consistent set.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from grasping.data.augment import AugmentConfig
from grasping.learning.config import NetConfig, TrainConfig
from grasping.sim.config import SimConfig

VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    # The angles study's variant (issue 15): does success rise with the angles sampled once the heightmap
    # resolves more than 64 px? At 96 px the networks see a rotation-padded 160 px square (cpu: 96), about
    # 2.8 times the network work; 96 px is also the real cell's cpu heightmap; the paper's 338 px is a GPU's.
    "cpu96": ("cpu", {"image_px": 96})
}
"""Scales that are another scale's presets with some of the cell's fields overridden: name -> (base, fields)."""

SCALES = ("smoke", "cpu", "paper", *VARIANTS)


def base_scale(name: str) -> str:
    """The preset a scale is built on: a variant's base, else the name itself (for per-preset tables of
    parts a variant does not override, such as the real cell's)."""
    return VARIANTS[name][0] if name in VARIANTS else name


@dataclass(frozen=True)
class Scale:
    """Everything a study needs to know about one scale."""

    name: str
    """Preset name: ``smoke`` (tests, seconds), ``cpu`` (a 2-core machine), ``paper`` (a GPU), or a variant."""
    sim: SimConfig
    """The simulated cell (image resolution, blocks per scene, physics)."""
    grasp_net: NetConfig
    """Teacher and student network."""
    proxy_net: NetConfig
    """Affordance proxy network."""
    grasp_train: TrainConfig
    """Teacher training (and the inference batch of labelling and validation)."""
    student_train: TrainConfig
    """Student training: the teacher's recipe; at ``cpu`` scale fewer epochs (see ``scale``)."""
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
            raise ValueError(f"Scale.n_angles_deploy={self.n_angles_deploy}: must divide n_angles={self.n_angles}")


CPU_STUDENT_EPOCHS = 4
"""Student epochs at ``cpu`` scale (the teacher's: 8)."""


def _student_train(name: str, grasp_train: TrainConfig) -> TrainConfig:
    # The paper trains the student exactly as the teacher (30 epochs). At cpu scale the students are most
    # of the simulated studies' cost; a student's epoch is every training scene (3 863), so its 4 epochs
    # are 1.2 times the all-labels teacher's 8 x 1 583 samples. Chosen by paired picks on the bank
    # (experiments/training_epochs.yaml, by a rule fixed before it ran): 4 epochs beat 2 at every label
    # fraction measured (+3.5, +3.6, +5.3 points, each resolved); 8 did not beat 4 (+2.0 [-0.8, +4.8] at
    # 0.1). Until then 2 epochs, chosen on the proxy's word (its per-epoch success was level from the
    # second epoch), which the simulator contradicted.
    if name == "cpu":
        return dataclasses.replace(grasp_train, epochs=CPU_STUDENT_EPOCHS)
    return grasp_train


def scale(name: str) -> Scale:
    """The named scale; an unknown name raises, listing the allowed ones."""
    if name not in SCALES:
        raise ValueError(f"scale {name!r} is unknown; allowed: {', '.join(SCALES)}")
    base, sim_fields = VARIANTS.get(name, (name, {}))
    grasp_train = TrainConfig.preset(base, role="grasp")
    return Scale(
        name=name,
        sim=SimConfig.preset(base, **sim_fields),
        grasp_net=NetConfig.preset(base, role="grasp"),
        proxy_net=NetConfig.preset(base, role="proxy"),
        grasp_train=grasp_train,
        student_train=_student_train(base, grasp_train),
        proxy_train=TrainConfig.preset(base, role="proxy"),
        augment=AugmentConfig.preset(base),
    )

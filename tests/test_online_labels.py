"""The released code's online pseudo-labels: the teacher labels each training batch as the student trains
(K angles and the n-th of N drawn per batch), and the step that trains such a student."""

from __future__ import annotations

import pytest
import torch

from grasping.learning.config import NetConfig
from grasping.learning.online_labels import OnlineLabelLoss
from grasping.learning.pseudo_labels import top_n_with_ban
from grasping.nets.rotation import RotationNet


def _teacher() -> RotationNet:
    torch.manual_seed(0)
    return RotationNet.from_config(NetConfig.preset("smoke", role="grasp"))


def _batch(size: int = 4, side: int = 32) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    return {
        "depth": torch.rand(size, 1, side, side, generator=gen) * 0.05,
        "row": torch.zeros(size, dtype=torch.long),
        "col": torch.zeros(size, dtype=torch.long),
        "angle_index": torch.zeros(size, dtype=torch.long),
        "success": torch.zeros(size),
    }


def _labeller(teacher: RotationNet, *, k: int, n: int) -> OnlineLabelLoss:
    return OnlineLabelLoss(
        base=lambda model, batch: torch.tensor(0.0),
        teacher=teacher,
        angles_sampled=k,
        top_n=n,
        n_angles=64,
        ban_radius_px=2,
    )


def test_with_every_angle_and_top_1_the_label_is_the_teachers_argmax():
    teacher, batch = _teacher(), _batch()
    labelled = _labeller(teacher, k=64, n=1).label(batch)
    with torch.inference_mode():
        scores = teacher(batch["depth"], torch.arange(64).expand(4, -1), 64)
    flat = scores.reshape(4, -1).argmax(1)
    side = batch["depth"].shape[-1]
    assert torch.equal(labelled["angle_index"], flat // (side * side))
    assert torch.equal(labelled["row"], flat % (side * side) // side)
    assert torch.equal(labelled["col"], flat % side)
    assert torch.equal(labelled["success"], torch.ones(4)) and labelled["depth"] is batch["depth"]


def test_angles_and_n_are_drawn_per_batch_from_the_seeded_generator():
    teacher, batch = _teacher(), _batch()
    labeller = _labeller(teacher, k=4, n=3)
    torch.manual_seed(7)
    first = [labeller.label(batch) for _ in range(6)]
    torch.manual_seed(7)  # fit seeds torch per epoch: a resumed epoch draws the same labels
    again = [labeller.label(batch) for _ in range(6)]
    for a, b in zip(first, again):
        assert all(torch.equal(a[key], b[key]) for key in ("row", "col", "angle_index"))
    # across the batches the draws differ (new angles, another n)
    assert len({tuple(x["angle_index"].tolist()) + tuple(x["row"].tolist()) for x in first}) > 1
    # each batch's labels are the n-th pick of the teacher's top-n over one draw of 4 angles
    torch.manual_seed(7)
    for labelled in first:
        angles = torch.randperm(64)[:4].sort().values
        nth = int(torch.randint(1, 4, ()).item())
        with torch.inference_mode():
            scores = teacher(batch["depth"], angles.expand(4, -1), 64)
        slot, row, col, _ = top_n_with_ban(scores, top_n=nth, ban_radius_px=2)
        assert torch.equal(labelled["row"], row[:, -1]) and torch.equal(labelled["col"], col[:, -1])
        assert torch.equal(labelled["angle_index"], angles[slot[:, -1]])


def test_the_teacher_is_frozen_and_the_loss_trains_the_student():
    teacher, batch = _teacher(), _batch()
    before = [p.detach().clone() for p in teacher.parameters()]
    from grasping.learning.teacher import ImitationLoss

    loss_fn = OnlineLabelLoss(
        base=ImitationLoss(), teacher=teacher, angles_sampled=16, top_n=1, n_angles=64, ban_radius_px=2
    )
    torch.manual_seed(3)
    student = RotationNet.from_config(NetConfig.preset("smoke", role="grasp"))
    loss = loss_fn(student, batch)
    loss.backward()
    assert torch.isfinite(loss) and any(p.grad is not None and p.grad.abs().sum() > 0 for p in student.parameters())
    assert all(torch.equal(a, b) for a, b in zip(before, teacher.parameters()))
    assert all(not p.requires_grad for p in teacher.parameters())


@pytest.mark.parametrize(
    ("k", "n", "words"), [(0, 1, "angles_sampled=0"), (65, 1, "angles_sampled=65"), (16, 0, "top_n=0")]
)
def test_bad_settings_are_refused(k, n, words):
    with pytest.raises(ValueError, match=words):
        _labeller(_teacher(), k=k, n=n)

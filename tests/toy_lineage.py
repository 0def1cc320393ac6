"""Toy steps of a teacher -> pseudo-labels -> student chain, no grasping: what the platform's run config
and ``ablations runs`` tables are tested on.

The module has a ``describe_scale`` hook (the settings of a scale each step reads, as the science's
step modules have) and no ``scale_fingerprint``, so its keys do not depend on it. Results declare their
``role`` (teacher, student) as the grasping steps do; the student reaches its teacher only through the
pseudo-label stage, so matching the two takes the lineage, not a direct ``needs``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from tests.toy_steps import SCALES as SCALES, Salt  # the scales its steps run at (ablations.scales)

SETTINGS = {
    "smoke": {"net.backbone": "tiny", "net.width": 8, "train.lr": 0.01, "train.epochs": 2, "train.batch": 4},
    "cpu": {"net.backbone": "small", "net.width": 32, "train.lr": 0.001, "train.epochs": 8, "train.batch": 8},
}
"""What each scale sets; every step here reads ``net`` and ``train``, the labeller only ``net``."""


def describe_scale(scale: str, step: str) -> dict[str, Any]:
    settings = SETTINGS.get(scale, SETTINGS["smoke"])
    read = ("net.",) if step == "label" else ("net.", "train.")
    return {k: v for k, v in settings.items() if k.startswith(read)}


def teach(ctx: Any, label_fraction: float, salt: Salt = "") -> dict[str, Any]:
    """A 'teacher' whose score grows with its labels: 0.5 + label_fraction / 4 (thirds are not round)."""
    return {
        "role": "teacher",
        "score": 0.5 + label_fraction / 4 + 1 / 3000,
        "entropy": 1.0 - label_fraction / 3,
        "n_train": int(round(1000 * label_fraction)),
        "seed": ctx.seed,
    }


def label(ctx: Any, angles_sampled: int, top_n: int, salt: Salt = "") -> dict[str, Any]:
    teacher = ctx.upstream("teacher")
    return {"n_labels": 100 * top_n, "angles": angles_sampled, "teacher_score": teacher.result["score"]}


def learn(ctx: Any, salt: Salt = "", **extra: Any) -> dict[str, Any]:
    """A 'student' a little better than its teacher (more so with more angles); ``extra`` params are only
    logged (long keys and values, to test MLflow's limits)."""
    labels = ctx.upstream("pseudo")
    gain = 0.01 * labels.params["angles_sampled"] / labels.params["top_n"] + 1 / 7000
    return {
        "role": "student",
        "score": labels.result["teacher_score"] + gain,
        "entropy": 0.5 + gain,
        "n_train": 123456,
        "agreement": 2 / 3,
    }


STUDY = """\
name: toy-lineage-{salt}
description: a teacher at two label fractions, pseudo-labels at two angle counts, a student of each
stages:
  teacher:
    step: tests.toy_lineage:teach
    params: {{salt: {salt}}}
    grid: {{label_fraction: [0.25, 1.0]}}
  pseudo:
    step: tests.toy_lineage:label
    needs: [teacher]
    params: {{salt: {salt}}}
    grid: {{angles_sampled: [4, 16], top_n: [2]}}
  student:
    step: tests.toy_lineage:learn
    needs: [pseudo]
    params: {{salt: {salt}, note: {note}, {long_key}: 1}}
summary: [teacher, student]
"""
LONG_VALUE = 7000
"""Characters of the student's ``note`` param: more than MLflow keeps of a value (6000)."""
LONG_KEY = "k" * 300
"""A student param named past MLflow's 250 characters of a key."""


@functools.cache
def lineage_sweep(tracking_uri: str) -> tuple[Path, Path, Any]:
    """(study file, runs dir, outcome) of the toy lineage study, run once per test session through the
    Python API (``ablations.sweep``), shared by the tests that read its runs back."""
    import io
    import tempfile
    import uuid

    import ablations
    from rich.console import Console

    root = Path(tempfile.mkdtemp(prefix="toy-lineage-"))
    study = root / "lineage.yaml"
    study.write_text(STUDY.format(salt=uuid.uuid4().hex[:8], note="n" * LONG_VALUE, long_key=LONG_KEY))
    outcome = ablations.sweep(
        study, tracking_uri=tracking_uri, runs_dir=root / "runs", console=Console(file=io.StringIO(), width=160)
    )
    return study, root / "runs", outcome

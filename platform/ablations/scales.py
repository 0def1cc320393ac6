"""The scales a study may run at: declared by its step modules, never named by the platform.

A scale is a name the platform hands each step as ``ctx.scale`` and hashes into its trial keys; what a
name means (how big a network, how many epochs) is the science's. A step module declares the names its
steps run at as a module-level tuple ``SCALES`` (e.g. ``("smoke", "cpu", "paper")``, the first being
the default); a module without one runs at any scale. A study may run at the scales every one of its
step modules declares (in the order of the first module that declares any), by default its own ``scale``
field, else the first of them; a study whose modules declare none must name its ``scale``.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable


def module_scales(module_name: str) -> tuple[str, ...] | None:
    """The ``SCALES`` that step module ``module_name`` declares, or None where it declares none;
    ``TypeError`` for a declaration that is not a non-empty tuple or list of distinct names."""
    declared = getattr(importlib.import_module(module_name), "SCALES", None)
    if declared is None:
        return None
    if (
        not isinstance(declared, (tuple, list))
        or not declared
        or len(set(declared)) != len(declared)
        or not all(isinstance(s, str) and s for s in declared)
    ):
        raise TypeError(
            f"{module_name}.SCALES = {declared!r}: a step module declares its scales as a tuple of "
            "distinct non-empty names, e.g. ('small', 'full')"
        )
    return tuple(declared)


def common_scales(step_paths: Iterable[str]) -> tuple[str, ...] | None:
    """The scales every module of ``step_paths`` (``module:function``) that declares any declares, in the
    first declarer's order; None where none declares any (then any name goes)."""
    common: tuple[str, ...] | None = None
    for path in step_paths:
        declared = module_scales(path.partition(":")[0])
        if declared is not None:
            common = declared if common is None else tuple(s for s in common if s in declared)
    return common


def check_scale(scale: str, *, allowed: tuple[str, ...]) -> str:
    """Return ``scale`` if it is one of ``allowed`` (``()``: any non-empty name), else raise ``ValueError``
    listing them."""
    if not isinstance(scale, str) or not scale:
        raise ValueError(f"scale {scale!r} is not a name")
    if allowed and scale not in allowed:
        raise ValueError(f"scale {scale!r} is unknown; allowed: {', '.join(allowed)}")
    return scale

"""What a step returns: the seam between a step and everything that reads its run afterwards.

A step returns a JSON-able dict, its result; ``ablations.context.run_trial`` logs it as the run's
``result.json`` and the readers of a sweep (``ablations runs``, the progress tables, ``ablations report``)
read it back. Two keys are reserved, every other one is the step's own:

- ``role`` (``ROLE``): what the run is, in the step's words (``teacher``, ``student``, ``proxy``,
  ``evaluation``, ...). The platform knows no science: ``ablations runs`` pairs a ``student`` with its
  own ``teacher`` for the difference columns, the report groups stages by role; neither guesses one from
  metric names where a result declares it (the report guesses only for runs logged before steps declared
  roles: ``dashboards.collect``).
- ``table`` (``TABLE``): a mapping of column -> scalar (number, string or bool), what the summary tables
  show for the trial, in that order. Without it, the result's top-level scalars are shown.

Keys that start with ``_`` are never shown.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

ROLE = "role"
TABLE = "table"


class ResultError(ValueError):
    """A step's result breaks the contract above; the message names the trial, the key and what is allowed."""


def _scalar(value: Any) -> bool:
    return isinstance(value, (int, float, str, bool))


def declared_role(result: Mapping[str, Any] | None) -> str | None:
    """The role a result declares, if it declares one."""
    role = (result or {}).get(ROLE)
    return role if isinstance(role, str) and role else None


def table_values(result: Mapping[str, Any] | None, *, trial: str = "a trial") -> dict[str, Any]:
    """The scalar entries a summary table shows for ``result``: its ``table`` if it has one, else its
    top-level scalars; ``ResultError`` when its ``table`` is not a mapping."""
    if not result:
        return {}
    if TABLE in result:
        source = result[TABLE]
        if not isinstance(source, Mapping):
            raise ResultError(
                f"{trial}: result key {TABLE!r} is {type(source).__name__} {source!r:.60}; "
                "it must be a mapping of column -> number, string or bool (ablations.stepresult)"
            )
    else:
        source = result
    return {k: v for k, v in source.items() if not str(k).startswith("_") and k != ROLE and _scalar(v)}

"""The platform from Python (a notebook, a script): ``ablations.sweep(path)`` and ``ablations.runs(sweep)``.

Both do what the commands do, in this process: find the tracking server (``tracking_uri``, else
``$MLFLOW_TRACKING_URI``, else the embedded server of the runs dir, started for the call and stopped
after it unless another user holds it, e.g. ``ablations ui``), and raise instead of printing an exit
code: ``SpecError`` for a bad study file, ``UsageError`` for a bad request (an unknown scale or sweep).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

from rich.console import Console

from ablations.cli import UsageError, tracking, usable_runs_root
from ablations.runs_table import RunsView, read_view

if TYPE_CHECKING:
    import pandas as pd

    from ablations.sweep import SweepOutcome


def view(sweep: str, *, runs_dir: str | Path | None = None, tracking_uri: str | None = None) -> RunsView:
    """The ``ablations runs`` view of ``sweep``: its tables, parent run and machine-readable forms."""
    where = SimpleNamespace(tracking_uri=tracking_uri, runs_dir=None if runs_dir is None else str(runs_dir))
    with tracking(where, must_exist=True) as (uri, _):
        found = read_view(uri, sweep)
    if found is None:
        raise UsageError(f"no sweep named {sweep!r} on {uri}")
    return found


def runs(sweep: str, *, runs_dir: str | Path | None = None, tracking_uri: str | None = None) -> pd.DataFrame:
    """The comparison table of ``sweep`` as a DataFrame: a row per trial of its summary stages (``stage``,
    ``trial``, ``status``, ``run_id``, grid values, results, ``Δ METRIC`` of students), as
    ``ablations runs SWEEP --json`` prints it."""
    return view(sweep, runs_dir=runs_dir, tracking_uri=tracking_uri).frame()


def sweep(
    path: str | Path,
    *,
    scale: str | None = None,
    force: Sequence[str] = (),
    address: str | None = None,
    runs_dir: str | Path | None = None,
    tracking_uri: str | None = None,
    console: Console | None = None,
    report: bool = True,
) -> SweepOutcome:
    """Run (or resume) the study file at ``path`` as ``ablations sweep`` does, in this process; its outcome
    (``exit_code``, ``records``, ``summary``, ``parent_run_id``). ``report``: print the end-of-sweep
    tables and commands on ``console`` (default: a console of this terminal or notebook)."""
    from ablations.plan import build_plan
    from ablations.spec import load_study, study_scale
    from ablations.sweep import forced_stages, report as print_report, run_sweep

    study = load_study(Path(path))
    if scale is not None:
        try:
            scale = study_scale(study, scale)
        except ValueError as e:
            raise UsageError(f"scale: {e}") from None
    forced_stages(study, list(force))  # a bad stage to force fails before anything starts
    build_plan(study, scale=scale)  # so does a plan past max_trials (or with duplicate trials)
    runs_root = usable_runs_root(None if runs_dir is None else str(runs_dir))
    console = console or Console(highlight=False)
    where = SimpleNamespace(tracking_uri=tracking_uri, runs_dir=None if runs_dir is None else str(runs_dir))
    with tracking(where) as (uri, browse):
        outcome = run_sweep(
            study,
            tracking_uri=uri,
            runs_root=runs_root,
            scale=scale,
            force=list(force),
            address=address,
            console=console,
        )
    if report:
        hint = f" --tracking-uri {tracking_uri}" if tracking_uri else (f" --runs-dir {runs_dir}" if runs_dir else "")
        print_report(console, outcome, sweep=study.name, browse=browse, where=hint)
    return outcome

"""The ``ablations report`` command group (plugged into ``ablations.cli`` as the ``report`` entry point of
the ``ablations.commands`` group, in pyproject.toml).

``ablations report SWEEP`` writes the sweep's HTML report (default ``<runs>/reports/<sweep>.html``),
logs it to the sweep's parent run, prints what it drew and what it could not, and where the page is.
Exit codes: 0 a page was written (warnings about missing data go to stderr), 2 an unknown sweep (the
message lists the sweeps there are) or bad options.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def _report(args: argparse.Namespace) -> int:
    # Heavy imports (mlflow, matplotlib) only when the command runs; the maps are read, no model runs.
    from ablations.cli import UsageError, tracking
    from ablations.server import resolve_runs_root
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from dashboards.collect import UnknownSweep
    from dashboards.report import build_report

    if args.scenes < 0:
        raise UsageError(f"--scenes {args.scenes}: must be 0 or more")
    console = Console(highlight=False)
    out = args.out or resolve_runs_root(args.runs_dir) / "reports"
    with tracking(args, must_exist=True) as (uri, _):
        try:
            with console.status(f"building the report of {args.sweep}"):
                outcome = build_report(
                    tracking_uri=uri,
                    sweep=args.sweep,
                    out_dir=Path(out),
                    scenes=args.scenes,
                    log=not args.no_log,
                    figures_dir=args.figures,
                )
        except UnknownSweep as e:
            raise UsageError(str(e)) from None
    for w in outcome.warnings:
        print(f"warning: {w}", file=sys.stderr, flush=True)
    table = Table(title=f"[bold]report of {escape(args.sweep)}[/]", title_justify="left")
    table.add_column("figure")
    table.add_column("shown")
    for title in outcome.drawn:
        table.add_row(escape(title), "[green]yes[/]")
    for title, why in outcome.missing.items():
        table.add_row(escape(title), f"[yellow]no[/]: {escape(why)}")
    console.print(table)
    if outcome.verdicts is not None:  # the numbers people come for, in the terminal as well
        verdicts = Table(title=f"[bold]{escape(outcome.verdicts.title)}[/]", title_justify="left")
        for column in outcome.verdicts.columns:
            verdicts.add_column(escape(column), overflow="fold")
        for row in outcome.verdicts.rows:
            verdicts.add_row(*map(escape, row))
        console.print(verdicts)
    if outcome.artifact:
        console.print(f"logged to parent run {outcome.parent_run_id} as {outcome.artifact}")
    for path in outcome.figure_files:
        print(f"figure: {path}")
    print(f"report: {outcome.path}", flush=True)
    return 0


def register(sub: Any) -> None:
    """Add ``report`` to the ``ablations`` subcommands."""
    from ablations.cli import add_tracking_options

    p = sub.add_parser("report", help="HTML report of a sweep: tables, figures with intervals, affordance maps")
    p.add_argument("sweep", help="sweep name (the study's name)")
    p.add_argument("--out", type=Path, help="folder for the page (default: <runs dir>/reports)")
    p.add_argument(
        "--scenes", type=int, default=3, help="scenes of the logged affordance maps to draw (default 3; 0: none)"
    )
    p.add_argument("--figures", type=Path, metavar="DIR", help="also write each drawn figure there as a PNG file")
    p.add_argument("--no-log", action="store_true", help="do not log the page to the sweep's parent run")
    add_tracking_options(p)
    p.set_defaults(handler=_report)

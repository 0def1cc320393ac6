"""``ablations runs SWEEP``: the comparison table of a sweep, read back from MLflow.

As text it fits the console it is given (the terminal's width, else ``$COLUMNS``, else 80: a pipe gets
80 columns unless it says otherwise), in blocks of columns where the table is wider, no number cut;
``--json`` and ``--csv`` print the same rows and columns for programs (``ablations.runs_table``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from rich.console import Console

from ablations.cli import add_tracking_options


def _runs(args: argparse.Namespace) -> int:
    from ablations.api import view
    from ablations.progress import print_summary
    from ablations.tablefit import DELTA

    found = view(args.sweep, runs_dir=args.runs_dir, tracking_uri=args.tracking_uri)
    if args.json:
        print(found.to_json(), flush=True)
        return 0
    if args.csv:
        sys.stdout.write(found.to_csv())
        return 0
    console = Console(highlight=False)
    print_summary(console, found.summary)
    if any(c.startswith(DELTA) for t in found.summary.tables for c in t.value_columns):
        console.print(f"{DELTA.strip()} METRIC: a student's METRIC minus its own teacher's (matched through lineage)")
    console.print(f"parent run: {found.parent_run_id}  (experiment {args.sweep})")
    console.print(f"each trial's run: ablations runs {args.sweep} --json (run_id)")
    if found.summary.replay_run_id:
        console.print(f"replay:  ablations replay {found.summary.replay_run_id}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("runs", help="print the comparison table of a sweep from MLflow")
    p.add_argument("sweep", help="sweep name (the study's name)")
    form = p.add_mutually_exclusive_group()
    form.add_argument("--json", action="store_true", help="print the rows as a JSON array of objects")
    form.add_argument("--csv", action="store_true", help="print the rows as CSV with a header line")
    add_tracking_options(p)
    p.set_defaults(handler=_runs)

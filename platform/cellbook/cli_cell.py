"""``ablations cell windows|book|list|cancel|status|clear-fault|grant-operator|serve``: robot time from the
command line.

Every command but ``serve`` talks to the cell service over HTTP (``--url``, default
``$ABLATIONS_CELL_URL`` or http://127.0.0.1:8765) as ``--user`` (default ``$ABLATIONS_CELL_USER``, else
the login name) with ``--token`` (``$ABLATIONS_CELL_TOKEN``) where the service checks tokens. Times are
ISO 8601 (a zone, or UTC is assumed), ``now`` or ``now+90s``; lengths ``90s``, ``30m``, ``4h``. A refused
request prints the service's reason and exits 2.
"""

from __future__ import annotations

import argparse
import getpass
import os
import re
import threading
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from cellbook.slots import shown_counts

DEFAULT_URL = "http://127.0.0.1:8765"
_SPAN = re.compile(r"^(\d+(?:\.\d+)?)([smhd])$")
_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400}


def parse_length(text: str) -> timedelta:
    m = _SPAN.match(text.strip())
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r}: write a length like 90s, 30m, 4h or 1d")
    return timedelta(seconds=float(m.group(1)) * _UNITS[m.group(2)])


def parse_time(text: str, *, now: datetime | None = None) -> datetime:
    now = now or datetime.now(UTC)
    text = text.strip()
    if text == "now":
        return now
    if text.startswith("now+"):
        return now + parse_length(text[4:])
    try:
        value = datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: write an ISO 8601 time (2030-05-06T08:00+00:00), now or now+10m"
        ) from None
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def parse_budget_entry(text: str) -> tuple[str, int]:
    """``NAME=N`` (a ``--budget`` entry) -> (name, N); the service checks the name and the range."""
    name, sep, amount = text.partition("=")
    if not sep or not name.strip() or not re.fullmatch(r"[+-]?\d+", amount.strip()):
        raise argparse.ArgumentTypeError(f"--budget {text!r}: write NAME=N, a name and a whole number (picks=400)")
    return name.strip(), int(amount)


def _client(args: argparse.Namespace) -> Any:
    from cellbook.cellclient import CellClient

    return CellClient(args.url, user=args.user, token=args.token)


def _bookings_table(rows: list[dict[str, Any]], title: str) -> Table:
    table = Table(title=title)
    for col in ("id", "owner", "study", "start", "end", "state", "budget", "done", "job"):
        table.add_column(col)
    for b in rows:
        table.add_row(
            str(b["id"]),
            b["owner"],
            b["study"],
            b["start"][:19],
            b["end"][:19],
            b["state"],
            shown_counts(b["budget"]),
            shown_counts(b["progress"]),
            b["job_id"],
        )
    return table


def _windows(args: argparse.Namespace) -> int:
    client, console = _client(args), Console(highlight=False)
    if args.open:
        start, end = parse_time(args.open[0]), parse_time(args.open[1])
        w = client.open_window(start=start, end=end, note=args.note)
        console.print(f"opened window {w['id']}: {w['start']} .. {w['end']}")
    table = Table(title="availability windows")
    for col in ("id", "start", "end", "opened by", "note"):
        table.add_column(col)
    for w in client.windows():
        table.add_row(str(w["id"]), w["start"][:19], w["end"][:19], w["opened_by"], w["note"])
    console.print(table)
    return 0


def _book(args: argparse.Namespace) -> int:
    client, console = _client(args), Console(highlight=False)
    b = client.book(
        study=args.study,
        models=args.models,
        start=parse_time(args.start),
        length_s=args.length.total_seconds(),
        budget=dict(args.budget) or None,
        picks=args.picks,
        epochs=args.epochs,
        note=args.note,
        new_job=args.new_job,
        job_id=args.job,
    )
    console.print(_bookings_table([b], f"booked slot {b['id']} (job {b['job_id']})"))
    return 0


def _list(args: argparse.Namespace) -> int:
    client = _client(args)
    rows = client.bookings(owner=args.user if args.mine else args.owner, states=args.state or None)
    Console(highlight=False).print(_bookings_table(rows, "bookings"))
    return 0


def _cancel(args: argparse.Namespace) -> int:
    b = _client(args).cancel(args.booking_id, reason=args.reason)
    Console(highlight=False).print(f"booking {b['id']} of {b['owner']} is {b['state']}")
    return 0


def _status(args: argparse.Namespace) -> int:
    s = _client(args).status()
    cell = s["cell"]
    table = Table(title=f"cell {cell['factory']}")
    table.add_column("what")
    table.add_column("value")
    busy = cell["busy"]
    rows = [
        ("started", str(cell["started"])),
        ("busy", busy["motion"] if busy else "idle"),
        ("fault", f"{cell['fault']['kind']}: {cell['fault']['message']}" if cell["fault"] else "none"),
        ("motions", str(cell["motions"])),
        ("active slot", str(s["active"]["id"]) if s["active"] else "none"),
        ("studies", ", ".join(s["studies"])),
    ]
    for row in rows:
        table.add_row(*row)
    Console(highlight=False).print(table)
    return 0


def _clear_fault(args: argparse.Namespace) -> int:
    cleared = _client(args).clear_fault()["cleared"]
    console = Console(highlight=False)
    if cleared is None:
        console.print("no fault was latched; the cell is ready")
    else:
        console.print(f"cleared the {cleared['kind']} fault ({cleared['message']}); the cell takes motions again")
    return 0


def _grant_operator(args: argparse.Namespace) -> int:
    _client(args).grant_operator(args.name)
    Console(highlight=False).print(f"{args.name} is an operator: may open windows, manage any booking, clear faults")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from ablations.cli import UsageError

    from cellbook.cellconfig import CellConfigError, check_before_start, load_cell_config

    try:  # every file the service reads, read before Ray or MLflow start: one message, exit 2
        config = load_cell_config(args.config, host=args.host, port=args.port)
        check_before_start(config)
    except CellConfigError as e:
        raise UsageError(str(e)) from None
    from ablations.runtime import sigterm_kept

    with sigterm_kept() as after_ray_init:
        return _serve_on_ray(args, config, after_ray_init=after_ray_init)


def _serve_on_ray(args: argparse.Namespace, config: Any, *, after_ray_init: Callable[[], None]) -> int:
    """The service on this process's Ray (started here unless one is up): SIGTERM stops it as Ctrl-C does,
    the slot book and the hardware actor closed, Ray shut down."""
    import ray
    from ablations.cli import UsageError, tracking
    from ablations.runtime import init_local_ray
    from ablations.server import resolve_runs_root

    from cellbook.cellservice import CellService

    console = Console(highlight=False)
    started_ray = False
    if not ray.is_initialized():
        # embedded: this machine is the robot's host, so its node carries the robot_cell resource
        extra: dict[str, Any] = {}
        if not args.address and config.resource:
            extra["resources"] = {config.resource: 1}
        if args.address:
            ray.init(address=args.address, include_dashboard=False, logging_level="WARNING", **extra)
        else:  # the robot's own Ray: no other machine may attach a driver to it (loopback only)
            init_local_ray(include_dashboard=False, logging_level="WARNING", **extra)
        started_ray = True
        after_ray_init()  # ray.init's own SIGTERM handler aborts with a stack dump, past the clean-up below
    try:
        with tracking(args) as (uri, _):
            service = CellService(config, tracking_uri=uri, runs_root=resolve_runs_root(args.runs_dir))
            try:
                url = service.start()
            except Exception as e:  # noqa: BLE001 - a cell that cannot start is the operator's config to fix
                raise UsageError(f"the cell did not start: {type(e).__name__}: {e}") from None
            console.print(
                f"cell service on {url} (Ctrl-C to stop); slot book {config.book}; cell {config.cell_factory}"
            )
            try:
                if not args.once:
                    threading.Event().wait()
            finally:
                service.stop()
    finally:
        if started_ray:
            ray.shutdown()
    return 0


def _client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=os.environ.get("ABLATIONS_CELL_URL", DEFAULT_URL), help="the cell service")
    p.add_argument("--user", default=os.environ.get("ABLATIONS_CELL_USER") or getpass.getuser(), help="who you are")
    p.add_argument(
        "--token", default=os.environ.get("ABLATIONS_CELL_TOKEN"), help="your token, if the service checks them"
    )


def _run(handler: Any) -> Any:
    def run(args: argparse.Namespace) -> int:
        from ablations.cli import UsageError

        from cellbook.cellclient import CellServiceError

        try:
            return handler(args)
        except CellServiceError as e:
            raise UsageError(f"{e.reason}: {e.message}") from None
        except argparse.ArgumentTypeError as e:
            raise UsageError(str(e)) from None

    return run


def register(sub: Any) -> None:
    cell = sub.add_parser("cell", help="the robot cell: availability windows, bookings, the cell service")
    csub = cell.add_subparsers(dest="cell_command", required=True, metavar="CELL_COMMAND")
    clients = []
    p = csub.add_parser("windows", help="list availability windows; --open START END opens one (operators)")
    p.add_argument("--open", nargs=2, metavar=("START", "END"))
    p.add_argument("--note", default="")
    p.set_defaults(handler=_run(_windows))
    clients.append(p)
    p = csub.add_parser("book", help="book a slot of cell time for a study")
    p.add_argument("study", help="a study the cell runs, e.g. real_eval")
    p.add_argument(
        "--models",
        nargs="+",
        required=True,
        metavar="NAME=RUN_ID",
        help="the models, in order: MLflow run ids or registered models models:/NAME@ALIAS "
        "(e.g. models:/label_fraction-student@f0.2), each bare or as name=REF",
    )
    p.add_argument("--start", required=True, help="ISO time, now or now+10m")
    p.add_argument("--length", required=True, type=parse_length, help="e.g. 90s, 30m, 4h")
    p.add_argument(
        "--budget",
        action="append",
        type=parse_budget_entry,
        default=[],
        metavar="NAME=N",
        help="what the job wants in all (over all its slots), in its study step's names (repeatable)",
    )
    p.add_argument("--picks", type=int, help="shorthand for --budget picks=N")
    p.add_argument("--epochs", type=int, help="shorthand for --budget epochs=N")
    p.add_argument("--new-job", action="store_true", help="start a new job instead of continuing your unfinished one")
    p.add_argument("--job", help="continue this job (e.g. one whose slot was cancelled) instead of your latest")
    p.add_argument("--note", default="")
    p.set_defaults(handler=_run(_book))
    clients.append(p)
    p = csub.add_parser("list", help="list bookings")
    p.add_argument("--mine", action="store_true", help="only yours")
    p.add_argument("--owner", help="only this user's")
    p.add_argument("--state", action="append", help="only bookings in this state (repeatable)")
    p.set_defaults(handler=_run(_list))
    clients.append(p)
    p = csub.add_parser("cancel", help="cancel a booking (its owner or an operator)")
    p.add_argument("booking_id", type=int)
    p.add_argument("--reason", default="")
    p.set_defaults(handler=_run(_cancel))
    clients.append(p)
    p = csub.add_parser("status", help="the cell's state: busy, faults, the active slot")
    p.set_defaults(handler=_run(_status))
    clients.append(p)
    p = csub.add_parser(
        "clear-fault", help="clear the cell's latched fault after a person has checked the cell (operators)"
    )
    p.set_defaults(handler=_run(_clear_fault))
    clients.append(p)
    p = csub.add_parser("grant-operator", help="make another user an operator (operators)")
    p.add_argument("name")
    p.set_defaults(handler=_run(_grant_operator))
    clients.append(p)
    for q in clients:
        _client_options(q)
    p = csub.add_parser("serve", help="run the cell service on the robot's host (slot book + hardware actor)")
    p.add_argument("--config", type=Path, required=True, help="cell service YAML (see cellbook.cellconfig)")
    p.add_argument("--host", help="bind address (default: the config's, else 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default: the config's, else 8765)")
    p.add_argument("--address", help="Ray cluster address (default: a local Ray whose node is the robot's)")
    p.add_argument("--once", action="store_true", help=argparse.SUPPRESS)  # start, check, stop: for tests
    from ablations.cli import add_tracking_options

    add_tracking_options(p)
    p.set_defaults(handler=_run(_serve))

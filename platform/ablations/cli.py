"""``ablations``: the command line of the platform (``sweep``, ``runs``, ``ui``, ``replay``).

Each command group registers its own subparser and handler (``handler(args) -> exit code``); another
group (``report``, ``cell``) plugs in as an entry point of the ``ablations.commands`` group (a package's
``[project.entry-points."ablations.commands"]`` in its pyproject.toml, naming its ``register(subparsers)``),
so the platform never names the packages that extend it. Handlers import heavy libraries (ray, mlflow)
lazily, and a sweep validates its study file before anything is started.

Exit codes: 0 ok, 1 some trial failed (or the tracking server would not start), 2 bad input,
130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from rich.console import Console

COMMAND_GROUP = "ablations.commands"
"""Entry-point group of the command groups that plug in: each names ``register(subparsers)``."""
UI_DEFAULT_PORT = 5000

Handler = Callable[[argparse.Namespace], int]


class UsageError(Exception):
    """Bad input that is not a study-file error: printed as one line, exit 2."""


def _console() -> Console:
    console = Console(highlight=False)
    if not console.is_terminal:
        console.width = 160  # logs and pipes: do not squeeze the summary tables into 80 columns
    return console


def add_tracking_options(p: argparse.ArgumentParser) -> None:
    """``--tracking-uri`` and ``--runs-dir``, shared by every command that reads or writes runs."""
    p.add_argument(
        "--tracking-uri",
        help="MLflow tracking server (default: $MLFLOW_TRACKING_URI, else an embedded server over the runs dir)",
    )
    p.add_argument("--runs-dir", help="runs root of the embedded server (default: $ABLATIONS_RUNS_DIR or ./runs)")


def usable_runs_root(runs_dir: str | None) -> Path:
    """The runs root, made if missing and written to once: a file in its place, a read-only file system or
    no permission is one line here (exit 2), not a traceback from whatever writes there first."""
    from ablations.server import RUNS_DIR_ENV, resolve_runs_root

    root = resolve_runs_root(runs_dir)
    name = "--runs-dir" if runs_dir else (f"${RUNS_DIR_ENV}" if os.environ.get(RUNS_DIR_ENV) else "runs dir")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UsageError(f"{name} {root}: a file is in the way; the runs dir must be a directory") from None
    except OSError as e:
        raise UsageError(f"{name} {root}: cannot create it: {e.strerror}") from None
    if not root.is_dir():
        raise UsageError(f"{name} {root}: not a directory; the runs dir must be a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=root)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UsageError(
            f"{name} {root}: cannot write there: {e.strerror}; the runs dir holds the runs, "
            "checkpoints and tracking database, so it must be writable"
        ) from None
    return root


@contextlib.contextmanager
def tracking(args: argparse.Namespace, *, must_exist: bool = False) -> Iterator[tuple[str, str]]:
    """Yield (tracking URI, how to browse it): the given server, else the embedded one for the runs dir."""
    from ablations.server import embedded_server, resolve_runs_root, running_server

    uri = getattr(args, "tracking_uri", None) or os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        yield uri, uri
        return
    root = resolve_runs_root(args.runs_dir)
    if must_exist and not (root / "mlflow.db").exists() and running_server(root) is None:
        raise UsageError(f"no runs under {root} (run a sweep first, or pass --runs-dir / --tracking-uri)")
    usable_runs_root(args.runs_dir)  # the embedded server writes its database, lock and log there
    hint = "ablations ui" + (f" --runs-dir {args.runs_dir}" if args.runs_dir else "")
    with embedded_server(root) as info:
        yield info.uri, hint


# ----------------------------------------------------------------------------- sweep


def _sweep(args: argparse.Namespace) -> int:
    from ablations.api import sweep
    from ablations.spec import load_study, study_scale

    if args.scale:
        try:  # the scales are the study's step modules': the file is read (and checked) first
            study_scale(load_study(args.file), args.scale)
        except ValueError as e:
            raise UsageError(f"--scale: {e}") from None
    # As ablations.sweep(path) runs it from Python: the study, --force and the plan are checked first.
    outcome = sweep(
        args.file,
        scale=args.scale,
        force=args.force,
        address=args.address,
        runs_dir=args.runs_dir,
        tracking_uri=args.tracking_uri,
        console=_console(),
    )
    return outcome.exit_code


def _register_sweep(sub: Any) -> None:
    p = sub.add_parser("sweep", help="run (or resume) a study file on Ray, tracked in MLflow")
    p.add_argument("file", type=Path, help="study YAML")
    p.add_argument("--scale", help="scale for every trial, one its step modules declare (default: the file's)")
    p.add_argument(
        "--force",
        action="append",
        default=[],
        metavar="STAGE",
        help="rerun this stage's trials and everything downstream (repeatable)",
    )
    p.add_argument("--address", help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray)")
    add_tracking_options(p)
    p.set_defaults(handler=_sweep)


# ----------------------------------------------------------------------------- runs


def compare(tracking_uri: str, sweep: str) -> tuple[str, Any] | None:
    """(parent run id, Summary) of the most recently opened parent run of ``sweep``; None if unknown."""
    from ablations.progress import build_summary
    from ablations.readback import read_sweep
    from ablations.track import Tracker

    found = read_sweep(Tracker(tracking_uri), sweep)
    if found is None:
        return None
    return found.parent.info.run_id, build_summary(found.summary_stages, found.records)


def _register_runs(sub: Any) -> None:
    from ablations.cli_runs import register  # text, --json and --csv: a module of its own

    register(sub)


# ----------------------------------------------------------------------------- ui


def _ui(args: argparse.Namespace) -> int:
    from ablations.server import (
        ServerInfo,
        free_port,
        port_is_free,
        resolve_runs_root,
        running_server,
        start_server,
        stop_server,
    )

    root = resolve_runs_root(args.runs_dir)
    existing = running_server(root)
    if existing is not None:
        print(f"MLflow UI of {root} is already served at {existing.uri}", flush=True)
        return 0
    usable_runs_root(args.runs_dir)
    port = args.port
    if port is None:
        port = UI_DEFAULT_PORT if port_is_free(UI_DEFAULT_PORT) else free_port()
    elif not port_is_free(port):
        raise UsageError(f"--port {port}: already in use on 127.0.0.1")
    import json
    from dataclasses import asdict

    proc, info = start_server(root, port=port)
    record = root / "server.json"
    record.write_text(json.dumps(asdict(info)))
    try:
        print(f"MLflow UI of {root}: {info.uri}  (Ctrl-C to stop)", flush=True)
        while proc.poll() is None:
            time.sleep(0.5)
        return 0 if proc.returncode == 0 else 1
    finally:
        stop_server(proc)
        with contextlib.suppress(OSError, ValueError):
            if ServerInfo(**json.loads(record.read_text())).pid == info.pid:
                record.unlink()


def _register_ui(sub: Any) -> None:
    p = sub.add_parser("ui", help="serve the MLflow UI of the runs dir on 127.0.0.1 until Ctrl-C")
    p.add_argument("--port", type=int, help=f"port (default {UI_DEFAULT_PORT}, or a free one if taken)")
    p.add_argument("--runs-dir", help="runs root (default: $ABLATIONS_RUNS_DIR or ./runs)")
    p.set_defaults(handler=_ui)


# ----------------------------------------------------------------------------- replay


def _replay(args: argparse.Namespace) -> int:
    import subprocess

    from ablations.record import (
        DEFAULT_GRPC_PORT,
        compare_episodes,
        describe_episodes,
        fetch_episode,
        format_episodes,
        has_display,
        viewer_launch,
    )
    from ablations.server import free_port, port_is_free, resolve_runs_root

    cache_root = resolve_runs_root(args.runs_dir) / "cache"
    with tracking(args, must_exist=True) as (uri, _):
        if args.list:
            print(format_episodes(describe_episodes(tracking_uri=uri, run_id=args.run_id, cache_root=cache_root)))
            return 0
        if args.compare is not None:
            path = compare_episodes(tracking_uri=uri, run_id=args.run_id, rows=args.compare, cache_root=cache_root)
        else:
            path = fetch_episode(tracking_uri=uri, run_id=args.run_id, index=args.episode or 0, cache_root=cache_root)
    if args.no_open:
        print(path, flush=True)
        return 0
    web = args.web or not has_display()
    grpc_port = DEFAULT_GRPC_PORT if port_is_free(DEFAULT_GRPC_PORT) else free_port()
    # The recording carries its own layout (its default blueprint): the file is all the viewer needs.
    launch = viewer_launch(path, web=web, port=args.port, grpc_port=grpc_port)
    if launch.url:
        print(f"rerun web viewer for {path}: {launch.url}  (Ctrl-C to stop)", flush=True)
    else:
        print(f"opening {path} in the rerun viewer", flush=True)
    # Own process group: `rerun` is a Python wrapper around the viewer binary, and both must stop.
    viewer = subprocess.Popen(launch.command, start_new_session=True)
    try:
        return viewer.wait()
    finally:
        # Ctrl-C or SIGTERM here must not leave the viewer (and its ports) behind.
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(viewer.pid, sig)
            try:
                viewer.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        with contextlib.suppress(ProcessLookupError):
            os.killpg(viewer.pid, signal.SIGKILL)


def _register_replay(sub: Any) -> None:
    p = sub.add_parser("replay", help="open an episode recording a trial logged, in the rerun viewer")
    p.add_argument("run_id", help="MLflow run id of the trial")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--episode",
        type=int,
        help="which episode, 0-based in the order of --list (default 0: "
        "the first model the run names, e.g. the teacher)",
    )
    which.add_argument(
        "--list", action="store_true", help="list the run's episodes (model, episode, picks, successes) and exit"
    )
    which.add_argument(
        "--compare",
        type=int,
        nargs="*",
        metavar="I",
        help="open episodes I J ... of --list side "
        "by side on one timeline (none given: the first, beside the same episode of the next model)",
    )
    p.add_argument("--web", action="store_true", help="use the web viewer (default when there is no display)")
    p.add_argument("--port", type=int, default=9090, help="web viewer port on 127.0.0.1 (default 9090)")
    p.add_argument(
        "--no-open",
        "--print-path",
        dest="no_open",
        action="store_true",
        help="only download the recording (or make the comparison) and print its path",
    )
    add_tracking_options(p)
    p.set_defaults(handler=_replay)


# ----------------------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ablations", description="Sweeps of step functions on Ray, tracked in MLflow, replayed in rerun."
    )
    from ablations import version

    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in (_register_sweep, _register_runs, _register_ui, _register_replay):
        register(sub)
    for register in plugged_commands():
        register(sub)
    return parser


def plugged_commands() -> list[Callable[[Any], None]]:
    """The ``register`` functions of the installed ``ablations.commands`` entry points, by name (an
    entry point installed twice, e.g. by two copies of one package on the path, registers once)."""
    from importlib.metadata import entry_points

    found = {point.name: point for point in entry_points(group=COMMAND_GROUP)}
    return [found[name].load() for name in sorted(found)]


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt so that servers and runs this command started are cleaned up."""

    def raise_interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, raise_interrupt)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _is_bad_input(error: BaseException) -> bool:
    """Errors that mean "the request was wrong" (exit 2), looked up without importing heavy modules."""
    from ablations.spec import SpecError

    kinds: list[type] = [SpecError, UsageError]
    for module, name in (("ablations.record", "ReplayError"), ("ablations.sweep", "SweepError")):
        if module in sys.modules:
            kinds.append(getattr(sys.modules[module], name))
    return isinstance(error, tuple(kinds))


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code (the console script exits with it)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help, or argparse's own usage errors
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    handler: Handler = args.handler
    try:
        with _sigterm_as_interrupt():
            return handler(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr, flush=True)
        return 130
    except Exception as e:
        if _is_bad_input(e):
            print(f"error: {e}", file=sys.stderr, flush=True)
            return 2
        server = sys.modules.get("ablations.server")
        if server is not None and isinstance(e, server.ServerError):
            print(f"error: {e}", file=sys.stderr, flush=True)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())

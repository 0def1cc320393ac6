"""pybullet, imported and connected without the banners its C layer prints on stdout and stderr.

pybullet's C code prints ``pybullet build time: ...`` to stderr when the module is imported and
``argv[0]=`` to stdout on every ``connect``: one pair of lines per process and per world, which in a
sweep is a pair per Ray actor, each with Ray's prefix. Python's ``sys.stdout`` never sees them, so they
are silenced at the OS level: fds 1 and 2 point at temporary files for the import and for the connect
only, and are restored after. Whatever else the C layer wrote in that window (a real error, or a line
from another thread) is written back to the fd it was meant for, so nothing but the banners is lost.

``grasping.sim`` imports this module before anything else of the package, so the first import of
pybullet in any process that uses the cell goes through here.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import tempfile
from collections.abc import Iterator
from typing import IO

# The lines pybullet prints on its own, and nothing else: matched at the start of a line.
_BANNERS = (b"pybullet build time:", b"argv[0]=")
_FDS = (1, 2)


def _flush_c_stdio() -> None:
    """Flush C's stdio buffers: where fd 1 is a file or pipe, printf output waits in them."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to ask (not on a libc platform): nothing buffered there
        pass


def _flush_python() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed or replaced stream: nothing of ours to push out
            if stream is not None:
                stream.flush()


def drop_banners(text: bytes) -> bytes:
    """``text`` without pybullet's banner lines; every other line kept as it was."""
    kept = [line for line in text.splitlines(keepends=True) if not line.lstrip().startswith(_BANNERS)]
    return b"".join(kept)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


@contextlib.contextmanager
def quiet_c_banners() -> Iterator[None]:
    """Run the body with fds 1 and 2 in temporary files; give back all they caught but pybullet's banners."""
    _flush_python()  # what Python already buffered belongs to the real stdout, not to the window
    try:
        saved = {fd: os.dup(fd) for fd in _FDS}
    except OSError:  # a closed fd 1 or 2: nothing would be printed anyway
        yield
        return
    sinks: dict[int, IO[bytes]] = {fd: tempfile.TemporaryFile() for fd in _FDS}
    try:
        for fd, sink in sinks.items():
            os.dup2(sink.fileno(), fd)
        yield
    finally:
        _flush_c_stdio()  # printf output still in C's buffer must land in the sink, not after the restore
        for fd in _FDS:
            os.dup2(saved[fd], fd)
            os.close(saved[fd])
        for fd, sink in sinks.items():
            sink.seek(0)
            kept = drop_banners(sink.read())
            sink.close()
            if kept:
                _write_all(fd, kept)


with quiet_c_banners():
    import pybullet as p
    from pybullet_utils import bullet_client


def new_client() -> bullet_client.BulletClient:
    """A fresh headless (DIRECT) pybullet client, connected without the ``argv[0]=`` line."""
    with quiet_c_banners():
        return bullet_client.BulletClient(connection_mode=p.DIRECT)

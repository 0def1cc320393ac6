"""A trial's checkpoint dir, mirrored to its MLflow run so that a retry on another node resumes from it.

On one machine the directory (``<runs>/checkpoints/<trial key>``) is simply still there when Ray retries
the trial. On a cluster the retry may land on another node, whose disk has no such directory: there the
platform mirrors it to the run's artifacts under ``checkpoint/``. A background thread of the attempt
uploads the directory whenever its files changed (checked every ``interval_s``), and once more when the
step raises; a new attempt that finds its local directory empty downloads the last upload first. A
SIGKILLed attempt loses at most what it wrote since the last upload.

Steps should write checkpoint files atomically (write a temporary name, then rename), as they should
on one machine: an upload, like a crash, may otherwise catch a file half written.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import threading
from pathlib import Path

from mlflow import MlflowClient

ARTIFACT_DIR = "checkpoint"
SYNC_ENV = "ABLATIONS_CHECKPOINT_SYNC_S"
DEFAULT_INTERVAL_S = 30.0

Snapshot = dict[str, tuple[int, int]]


def _snapshot(directory: Path) -> Snapshot:
    """Relative path -> (size, mtime) of every file: what changed since the last upload."""
    out: Snapshot = {}
    for path in directory.rglob("*"):
        with contextlib.suppress(OSError):  # a file replaced while we look is seen next time
            if path.is_file():
                st = path.stat()
                out[path.relative_to(directory).as_posix()] = (st.st_size, st.st_mtime_ns)
    return out


class CheckpointSync:
    """Mirror of one attempt's checkpoint dir in its run's artifacts (see the module docstring)."""

    def __init__(self, *, client: MlflowClient, run_id: str, directory: Path, interval_s: float | None = None) -> None:
        self._client, self._run_id, self._dir = client, run_id, directory
        self._interval = interval_s if interval_s is not None else float(os.environ.get(SYNC_ENV, DEFAULT_INTERVAL_S))
        self._pushed: Snapshot = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def restore(self) -> int:
        """If the local dir is empty, download the run's last uploaded checkpoint; files restored."""
        if any(self._dir.iterdir()):
            return 0
        if not self._client.list_artifacts(self._run_id, ARTIFACT_DIR):
            return 0
        with tempfile.TemporaryDirectory(prefix="ablations-ckpt-") as tmp:
            local = Path(self._client.download_artifacts(self._run_id, ARTIFACT_DIR, tmp))
            shutil.copytree(local, self._dir, dirs_exist_ok=True)
        self._pushed = _snapshot(self._dir)
        return len(self._pushed)

    def push(self) -> bool:
        """Upload the directory if any file changed since the last upload; True if it uploaded."""
        with self._lock:
            now = _snapshot(self._dir)
            if not now or now == self._pushed:
                return False
            self._client.log_artifacts(self._run_id, str(self._dir), ARTIFACT_DIR)
            self._pushed = now
            return True

    def start(self) -> None:
        def loop() -> None:
            while not self._stop.wait(self._interval):
                with contextlib.suppress(Exception):  # a failed upload is retried at the next tick
                    self.push()

        self._thread = threading.Thread(target=loop, name="ablations-checkpoint-sync", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self._interval + 5)

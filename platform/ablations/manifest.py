"""Content digests of a trial's artifacts: written in the worker at finish, checked before a reuse.

A finished trial's run carries ``manifest.json``: every artifact it holds (``result.json``, the model
files, datasets, episodes) with its size, and the SHA-256 of each file this attempt uploaded (taken as
it was sent, by ``ablations.track``'s upload guard; a file uploaded by another process has its size
only). The run's tag ``ablations.manifest_sha256`` is the digest of the manifest, set last, so a run
whose worker died before it has none.

Before a sweep reuses such a run, ``check_run`` reads the manifest back (its digest must match the
tag), the result (its digest must match the manifest) and the artifact listing (every file of the
manifest present, at its size). A model's content is not downloaded to be checked: a resume would then
cost every model and dataset of every reused run; its digest is in the manifest for who reads it.

What this detects: a result changed after its run finished, an artifact removed, truncated or grown,
a run that claims a manifest it does not have. What it cannot: someone with write access to the
tracking server can write a consistent run (result, manifest and tag) from scratch; which experiments
are trusted at all is ``ablations.reuse``'s part.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mlflow import MlflowClient
from mlflow.entities import Run

from ablations.checkpoints import ARTIFACT_DIR as CHECKPOINT_DIR
from ablations.track import RESULT_ARTIFACT, uploaded_digests

TAG_MANIFEST = "ablations.manifest_sha256"
MANIFEST_ARTIFACT = "manifest.json"
FORMAT = 1


def sha256(data: bytes | str) -> str:
    """The digest of ``data``; text as MLflow's ``log_text`` stores it (UTF-8)."""
    return hashlib.sha256(data.encode("utf-8") if isinstance(data, str) else data).hexdigest()


def listed_files(client: MlflowClient, run_id: str, path: str | None = None) -> Iterator[tuple[str, int]]:
    """Every artifact file of a run (path, size), walking its directories; the checkpoint mirror (a
    retry's state, not a product of the trial) and the manifest itself left out."""
    for info in client.list_artifacts(run_id, path):
        if info.path in (CHECKPOINT_DIR, MANIFEST_ARTIFACT):
            continue
        if info.is_dir:
            yield from listed_files(client, run_id, info.path)
        else:
            yield info.path, int(info.file_size or 0)


def write_manifest(*, client: MlflowClient, run_id: str) -> str:
    """Log ``manifest.json`` of what the run holds now, then its digest as a tag (last: a run with the
    tag has its whole manifest). Called in the worker after ``result.json``, before the driver marks the
    run FINISHED; returns the digest. ``result.json`` is read back to digest exactly what is stored."""
    digests = uploaded_digests(run_id)
    result = _download(client, run_id, RESULT_ARTIFACT)
    if result is not None:
        digests[RESULT_ARTIFACT] = sha256(result)
    files: dict[str, dict[str, Any]] = {}
    for path, size in sorted(listed_files(client, run_id)):
        files[path] = {"size": size, **({"sha256": digests[path]} if path in digests else {})}
    text = json.dumps({"format": FORMAT, "files": files}, indent=1, sort_keys=True)
    client.log_text(run_id, text, MANIFEST_ARTIFACT)
    digest = sha256(text)
    client.set_tag(run_id, TAG_MANIFEST, digest)
    return digest


@dataclass(frozen=True)
class Checked:
    """What ``check_run`` found: the result to reuse (``problem`` None), or why the run may not be."""

    result: dict[str, Any] | None = None
    problem: str | None = None
    legacy: bool = False
    """The run finished before manifests were logged: its result exists, nothing else was checked."""


def _download(client: MlflowClient, run_id: str, path: str) -> bytes | None:
    """The bytes of a run's artifact as stored (None: missing or unreadable; the caller says which)."""
    try:
        with tempfile.TemporaryDirectory(prefix="ablations-verify-") as tmp:
            return Path(client.download_artifacts(run_id, path, tmp)).read_bytes()
    except Exception:  # noqa: BLE001 - whatever the store answers, the run is not reusable
        return None


def _manifest_files(client: MlflowClient, run_id: str, digest: str) -> tuple[Mapping[str, Any] | None, str | None]:
    data = _download(client, run_id, MANIFEST_ARTIFACT)
    if data is None:
        return None, f"it has the tag {TAG_MANIFEST} but no readable {MANIFEST_ARTIFACT}"
    if sha256(data) != digest:
        return None, f"its {MANIFEST_ARTIFACT} does not match its tag {TAG_MANIFEST} (changed after it finished)"
    try:
        files = json.loads(data.decode("utf-8"))["files"]
        if not isinstance(files, dict) or not all(isinstance(entry, dict) for entry in files.values()):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        return None, f"its {MANIFEST_ARTIFACT} is not a manifest"
    return files, None


def check_run(client: MlflowClient, run: Run) -> Checked:
    """Read back and verify a FINISHED trial run: its result, and with a manifest its result's digest and
    every listed file present at its size. A run without the manifest tag is ``legacy``."""
    run_id = run.info.run_id
    data = _download(client, run_id, RESULT_ARTIFACT)
    digest = run.data.tags.get(TAG_MANIFEST)
    if data is None:
        return Checked(problem=f"it has no readable {RESULT_ARTIFACT}")
    try:
        result = json.loads(data.decode("utf-8"))
    except ValueError:
        return Checked(problem=f"its {RESULT_ARTIFACT} is not JSON")
    if not isinstance(result, dict):
        return Checked(problem=f"its {RESULT_ARTIFACT} is not a JSON object")
    if digest is None:
        return Checked(result=result, legacy=True)
    files, problem = _manifest_files(client, run_id, digest)
    if files is None:
        return Checked(problem=problem)
    if files.get(RESULT_ARTIFACT, {}).get("sha256") != sha256(data):
        return Checked(
            problem=f"its {RESULT_ARTIFACT} does not match the digest in its manifest (changed after it finished)"
        )
    present = dict(listed_files(client, run_id))
    for path, entry in files.items():
        if path not in present:
            return Checked(problem=f"its artifact {path} is missing")
        if present[path] != entry.get("size"):
            return Checked(
                problem=f"its artifact {path} has {present[path]} bytes, its manifest says {entry.get('size')}"
            )
    return Checked(result=result)

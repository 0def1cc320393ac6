"""Parquet datasets as MLflow dataset inputs, so that a run's lineage is clickable in MLflow's UI.

A trial context logs one whenever a step logs a Parquet dataset (a directory of ``.parquet`` files, or one
such file) as an artifact, context ``produced``, and whenever a step reads one from an upstream trial,
context ``input``: the same name, source and digest on both runs, so MLflow shows one dataset used by the
run that made it and by every run that trained on it. The digest hashes the files' names and bytes
(``parquet_digest``), so anyone can check a downloaded copy against it; the source is the producing
run's artifact (``runs:/RUN/PATH``); the profile counts rows and files, read from the Parquet footers.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from mlflow import MlflowClient
from mlflow.entities import Dataset, DatasetInput, InputTag
from mlflow.exceptions import MlflowException

SOURCE_TYPE = "mlflow_artifact"
"""The source type of these datasets: an artifact of an MLflow run (``runs:/RUN/PATH``)."""
CONTEXT_TAG = "mlflow.data.context"
PRODUCED, INPUT = "produced", "input"
DIGEST_HEX = 32
"""Hex digits of the digest kept (MLflow stores at most 36)."""
_CHUNK = 1 << 20
_ATTEMPTS = 4
"""Tries of one dataset input: MLflow's stores look the dataset up, then insert it, so two trials that log
the same dataset at the same moment race, and the loser's insert breaks the unique (experiment, name,
digest) constraint; on the next try it finds the winner's row and only links it."""
_DUPLICATE = ("UNIQUE constraint failed", "duplicate key value violates unique constraint", "Duplicate entry")


def parquet_files(path: Path) -> list[Path]:
    """The Parquet files of a dataset at ``path`` (a directory, searched recursively, or one file), sorted;
    empty where ``path`` holds none (then it is no dataset)."""
    path = Path(path)
    if path.is_file():
        return [path] if path.suffix == ".parquet" else []
    if path.is_dir():
        return sorted(p for p in path.rglob("*.parquet") if p.is_file())
    return []


def parquet_digest(path: Path) -> str:
    """sha256 over each Parquet file's path (relative to ``path``) and bytes, in sorted order; first 32 hex."""
    path = Path(path)
    digest = hashlib.sha256()
    for file in parquet_files(path):
        rel = file.name if path.is_file() else file.relative_to(path).as_posix()
        digest.update(rel.encode() + b"\0")
        with file.open("rb") as f:
            while block := f.read(_CHUNK):
                digest.update(block)
        digest.update(b"\0")
    return digest.hexdigest()[:DIGEST_HEX]


def _profile(files: list[Path]) -> str:
    try:
        import pyarrow.parquet as pq

        rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    except Exception:  # noqa: BLE001 - the profile is a courtesy; an unreadable footer leaves it out
        return json.dumps({"files": len(files)})
    return json.dumps({"num_rows": rows, "files": len(files)})


def log_parquet_input(
    client: MlflowClient, *, run_id: str, local_path: Path, source_run_id: str, artifact_path: str, context: str
) -> bool:
    """Log the Parquet dataset at ``local_path`` (artifact ``artifact_path`` of run ``source_run_id``) as a
    dataset input of ``run_id`` with ``context``; False (nothing logged) where it holds no Parquet file."""
    files = parquet_files(local_path)
    if not files:
        return False
    rel = artifact_path.strip("/")
    dataset = Dataset(
        name=rel.rsplit("/", 1)[-1] or Path(local_path).name,
        digest=parquet_digest(local_path),
        source_type=SOURCE_TYPE,
        source=json.dumps({"uri": f"runs:/{source_run_id}/{rel}"}),
        profile=_profile(files),
    )
    inputs = [DatasetInput(dataset=dataset, tags=[InputTag(key=CONTEXT_TAG, value=context)])]
    for attempt in range(_ATTEMPTS):
        try:
            client.log_inputs(run_id, datasets=inputs)
            return True
        except MlflowException as e:
            if attempt == _ATTEMPTS - 1 or not any(text in str(e) for text in _DUPLICATE):
                raise
            time.sleep(0.05 * (attempt + 1))
    return True

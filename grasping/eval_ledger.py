"""The finished jobs of one simulated evaluation, kept in its trial's checkpoint folder, so that an
interrupted evaluation resumes where it stopped instead of starting over (the paper's 25 000 episodic
picks per model are over an hour on a laptop).

Each finished job is one JSON file (its picks and costs) and, where it made one, its rerun recording beside
it. Both are written under a temporary name and renamed, the recording first, so a job is either whole in
the ledger or absent; a file that cannot be read back is ignored (its job is simply run again: episodes
are a pure function of the evaluation's setup, so the redone job gives the same picks).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

from grasping.evaluation import EpisodeJob, JobResult, PickRecord

EPISODE_LEDGER = "episode_jobs"
"""The ledger's folder in the evaluation trial's checkpoint folder."""

JobKey = tuple[str, int]
"""(model, episode): what identifies an episode job within one evaluation."""

_COSTS = tuple(f.name for f in dataclasses.fields(JobResult) if f.name not in ("records", "recording"))
"""A job result's fields other than its picks and recording: kept as they are, as JSON values."""


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class JobLedger:
    """Finished episode jobs in ``directory`` (one evaluation's own: its trial's checkpoint folder)."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)

    def _stem(self, key: JobKey) -> Path:
        digest = hashlib.sha256(json.dumps(list(key)).encode()).hexdigest()[:16]
        return self.directory / f"episode-{key[1]:06d}-{digest}"

    def append(self, job: EpisodeJob, result: JobResult) -> None:
        """Keep ``job``'s result (``on_done`` of the evaluation's map)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        stem = self._stem((job.model, job.episode))
        if result.recording is not None:
            _write(stem.with_suffix(".rrd"), result.recording)
        body = {
            "model": job.model,
            "episode": job.episode,
            "recorded": result.recording is not None,
            "records": [dataclasses.asdict(r) for r in result.records],
            **{name: getattr(result, name) for name in _COSTS},
        }
        _write(stem.with_suffix(".json"), json.dumps(body).encode())

    def load(self) -> dict[JobKey, JobResult]:
        """Every job kept whole, by (model, episode)."""
        found: dict[JobKey, JobResult] = {}
        if not self.directory.is_dir():
            return found
        for path in sorted(self.directory.glob("episode-*.json")):
            try:
                body = json.loads(path.read_text())
                key = (str(body["model"]), int(body["episode"]))
                recording = path.with_suffix(".rrd").read_bytes() if body["recorded"] else None
                result = JobResult(
                    records=[PickRecord(**r) for r in body["records"]],
                    recording=recording,
                    **{name: body[name] for name in _COSTS},
                )
            except (OSError, ValueError, KeyError, TypeError):
                continue  # not whole: the job runs again
            if path.with_suffix("").name == self._stem(key).name:
                found[key] = result
        return found

"""What a trial reads, and the lineage of what it reads and writes (the ``ctx`` of ``ablations.context``
hands its ``upstream``, ``gathered`` and ``registered_model`` calls to ``TrialInputs``).

- The upstream trials the driver shipped with the task (``UpstreamInfo``, read as ``UpstreamRun``s of
  ``ablations.upstream``), by the name the study file gives them, and the trials of a stage it gathers.
- The finished run behind a registered model's alias (``models:/NAME@ALIAS``, ``ablations.registry``),
  read as an upstream trial; the trial's run is tagged with what the alias meant when it read it.
- Lineage: a Parquet dataset the trial reads from an upstream run, or logs itself, becomes a dataset
  input of its run (``ablations.datasets``), once per artifact. Lineage is a courtesy: a failure to log
  it is a warning, never a failed trial.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

from mlflow import MlflowClient
from mlflow.entities import LoggedModelInput

from ablations.datasets import INPUT, PRODUCED, log_parquet_input
from ablations.registry import TAG_REGISTERED, AliasRef, logged_model_id, parse_alias_ref, resolve_alias
from ablations.track import RESULT_ARTIFACT, TAG_KEY, TAG_STAGE
from ablations.upstream import UpstreamInfo, UpstreamRun

__all__ = ["TrialInputs"]

_log = logging.getLogger(__name__)


class TrialInputs:
    """The runs one trial attempt reads (its run is ``run_id``, its stage ``stage``), downloaded into
    ``cache_root``."""

    def __init__(
        self,
        *,
        client: MlflowClient,
        run_id: str,
        stage: str,
        upstream: Mapping[str, UpstreamInfo],
        tracking_uri: str,
        cache_root: Path,
    ) -> None:
        self._client, self._run_id, self._stage = client, run_id, stage
        self._tracking_uri, self._cache = tracking_uri, cache_root
        self._upstream = {name: self._read(info) for name, info in upstream.items()}
        self._inputs: set[tuple[str, str]] = set()

    def _read(self, info: UpstreamInfo) -> UpstreamRun:
        return UpstreamRun(info, tracking_uri=self._tracking_uri, cache_root=self._cache, on_read=self._log_input)

    def upstream(self, stage: str) -> UpstreamRun:
        """The upstream trial the study names ``stage`` for this one; ``KeyError`` naming what it needs."""
        try:
            return self._upstream[stage]
        except KeyError:
            needs = ", ".join(self._upstream) or "nothing"
            raise KeyError(f"stage {self._stage!r} does not need {stage!r}; it needs: {needs}") from None

    def gathered(self, stage: str) -> list[UpstreamRun]:
        """Every trial of a stage this one gathers (its ``gather``), in plan order."""
        found = [run for key, run in self._upstream.items() if run.stage == stage and key != stage]
        if not found:
            raise KeyError(f"stage {self._stage!r} gathers no trials of {stage!r}")
        return found

    def registered_model(self, uri: str, *, field: str = "models") -> UpstreamRun:
        """The finished run behind ``models:/NAME@ALIAS`` (``ablations.registry``), read as an upstream trial:
        its stage, params, result and artifacts; ``UnknownModel`` naming ``field`` and the value where the
        alias names nothing."""
        version = resolve_alias(self._client, uri, field=field)
        run_id = str(version.run_id)
        run = self._client.get_run(run_id)
        ref = parse_alias_ref(uri)
        assert isinstance(ref, AliasRef)  # resolve_alias refused anything else
        # What the alias meant when this trial read it (an alias moves; the trial's key does not).
        self._client.set_tag(self._run_id, f"{TAG_REGISTERED}.{ref.label}", f"{run_id} (version {version.version})")
        model_id = logged_model_id(version)
        if model_id:  # the logged model as an input: MLflow links the two runs
            with contextlib.suppress(Exception):
                self._client.log_inputs(self._run_id, models=[LoggedModelInput(model_id=model_id)])
        info = UpstreamInfo(
            stage=run.data.tags.get(TAG_STAGE, ref.name),
            key=run.data.tags.get(TAG_KEY, run_id),
            run_id=run_id,
            params=dict(run.data.params),
            result={},
            name=ref.label,
        )
        # The result first, read without lineage: result.json is no dataset.
        unread = UpstreamRun(info, tracking_uri=self._tracking_uri, cache_root=self._cache)
        result = json.loads(unread.artifact(RESULT_ARTIFACT).read_text())
        return self._read(replace(info, result=result))

    def log_produced(self, local: Path, *, artifact_path: str) -> None:
        """``local``, just logged at ``artifact_path`` of this trial's run: a dataset input of that run if it
        is a Parquet dataset."""
        self._log_dataset(local, source_run_id=self._run_id, artifact_path=artifact_path, context=PRODUCED)

    def _log_input(self, upstream: UpstreamRun, path: str, local: Path) -> None:
        """An upstream artifact this trial read: a Parquet dataset becomes one of its dataset inputs, once."""
        if (upstream.run_id, path) in self._inputs:
            return
        self._inputs.add((upstream.run_id, path))
        self._log_dataset(local, source_run_id=upstream.run_id, artifact_path=path, context=INPUT)

    def _log_dataset(self, local: Path, *, source_run_id: str, artifact_path: str, context: str) -> None:
        try:
            log_parquet_input(
                self._client,
                run_id=self._run_id,
                local_path=local,
                source_run_id=source_run_id,
                artifact_path=artifact_path,
                context=context,
            )
        except Exception as e:  # noqa: BLE001 - lineage is a courtesy: an hour of training never fails for it
            _log.warning("dataset input %s of run %s not logged: %s", artifact_path, source_run_id, e)

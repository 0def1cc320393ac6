"""The cell service's configuration: one YAML file on the robot's host, checked field by field at load.

Example (``cell.yaml``)::

    book: /var/lib/ablations/slots.sqlite
    cell_factory: grasping.real.cell:RealCell.from_file
    cell_kwargs: {path: /etc/ablations/real_cell.yaml}
    studies: [experiments/real_eval.yaml]
    tokens_file: /etc/ablations/cell_tokens.json

Relative paths are taken from the config file's folder. Listening beyond loopback needs a tokens file:
without one the service trusts whoever can reach it to say who they are, which holds only on one host.
"""

from __future__ import annotations

import ipaddress
import json
import os
import socket
import stat
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

MODEL_ARTIFACT = "model/model.pt"
"""Where a model run holds its model file (the training steps log it there): the cell side's one spelling."""


class CellConfigError(ValueError):
    """The cell service config is invalid; names the file and the field."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class CellServiceConfig(BaseModel):
    """Where the slot book lives, which cell the actor hosts, and how the service listens."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    book: Path = Field(description="The slot book's SQLite file (created on first use).")
    cell_factory: str = Field(
        pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$",
        description="Import path 'module:Callable' that builds the cell inside the actor.",
    )
    cell_kwargs: dict[str, Any] = Field(
        default_factory=dict, description="Keyword arguments of cell_factory (JSON-able)."
    )
    studies: list[Path] = Field(
        min_length=1, description="Study files this cell runs; a booking names one by its name."
    )
    host: str = Field("127.0.0.1", description="Address the HTTP API binds (loopback unless a tokens file is given).")
    port: int = Field(8765, ge=0, le=65535, description="TCP port of the HTTP API (0: any free port).")
    tokens_file: Path | None = Field(None, description="JSON {user: token} proving identities; mode 0600.")
    actor_name: str = Field("robot-cell", min_length=1, description="Name of the hardware actor in Ray.")
    resource: str | None = Field("robot_cell", description="Custom Ray resource of the robot's node (None: any node).")
    model_artifact: str = Field(MODEL_ARTIFACT, min_length=1, description="Artifact path of a model run's model file.")
    stop_margin_s: float = Field(
        30.0,
        ge=0,
        description="A job stops when its slot ends within this many seconds "
        "(about one pick, so the next slot starts on time).",
    )
    min_slot_s: float = Field(300.0, gt=0, description="Shortest slot that may be booked, seconds.")
    max_slot_s: float = Field(86400.0, gt=0, description="Longest slot that may be booked, seconds.")
    poll_s: float = Field(1.0, gt=0, description="How often the scheduler looks for a slot that has begun, seconds.")
    cpus: int = Field(1, ge=1, description="Threads the job's step may use (policy inference).")
    request_timeout_s: float = Field(
        5.0,
        gt=0,
        le=300,
        description="A request's head and body must arrive within "
        "this many seconds of its first byte (of connecting, for a connection's first request), or it is "
        "answered 408 and the connection closed (slow clients).",
    )
    max_body_bytes: int = Field(65536, ge=1024, le=16 * 2**20, description="Largest request body accepted, bytes.")
    handlers: int = Field(8, ge=1, le=256, description="Threads answering requests; more wait briefly, then get 503.")
    operators: list[str] = Field(
        default_factory=list,
        description="Users made operators of the slot book when the "
        "service starts (whoever may edit this file on the robot's host is trusted).",
    )

    @model_validator(mode="after")
    def _check(self) -> CellServiceConfig:
        if not is_loopback(self.host) and self.tokens_file is None:
            raise ValueError(f"host={self.host!r} is not loopback: give tokens_file so that users prove who they are")
        if self.max_slot_s < self.min_slot_s:
            raise ValueError(f"max_slot_s={self.max_slot_s} is below min_slot_s={self.min_slot_s}")
        try:
            json.dumps(self.cell_kwargs)
        except TypeError as e:
            raise ValueError(f"cell_kwargs must be JSON-able: {e}") from None
        return self

    def load_tokens(self) -> dict[str, str] | None:
        """The {user: token} map, or None without a tokens file (identity from the user header alone)."""
        if self.tokens_file is None:
            return None
        path = self.tokens_file
        try:
            mode = path.stat().st_mode
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise CellConfigError(f"{path}: tokens_file cannot be read as JSON ({e})") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise CellConfigError(
                f"{path}: tokens_file is readable by others (mode {stat.S_IMODE(mode):o}); chmod 600 it"
            )
        if not isinstance(data, dict) or not all(
            isinstance(k, str) and isinstance(v, str) and len(v) >= 16 for k, v in data.items()
        ):
            raise CellConfigError(f"{path}: tokens_file must map user names to tokens of at least 16 characters")
        return dict(data)


def load_cell_config(path: str | os.PathLike[str], **overrides: Any) -> CellServiceConfig:
    """Read and check a cell service YAML file; ``overrides`` (e.g. ``host``, ``port``) win over the file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as e:
        raise CellConfigError(f"{path}: cannot read the cell config ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise CellConfigError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise CellConfigError(f"{path}: a cell config is a mapping of fields: {sorted(CellServiceConfig.model_fields)}")
    data.update({k: v for k, v in overrides.items() if v is not None})
    base = path.resolve().parent
    for key in ("book", "tokens_file"):
        if isinstance(data.get(key), str):
            data[key] = str(base / data[key])
    if isinstance(data.get("studies"), list):
        data["studies"] = [str(base / s) if isinstance(s, str) else s for s in data["studies"]]
    try:
        return CellServiceConfig.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "<file>"
        allowed = (
            f"; allowed fields: {sorted(CellServiceConfig.model_fields)}" if err["type"] == "extra_forbidden" else ""
        )
        raise CellConfigError(f"{path}: field {where!r}: {err['msg']}{allowed}") from None


def check_before_start(config: CellServiceConfig) -> None:
    """Read what the service reads when it starts (tokens file, study files, slot book, the port), so a
    mistake in any of them is one message before Ray or MLflow start; raises ``CellConfigError``."""
    from ablations.spec import SpecError, load_study

    from cellbook.slotbook import SlotBook, SlotBookError

    config.load_tokens()
    for path in config.studies:
        try:
            load_study(path)
        except SpecError as e:
            raise CellConfigError(f"field 'studies': {e}") from None
    try:
        SlotBook(config.book)
    except (SlotBookError, OSError) as e:
        raise CellConfigError(f"field 'book': {e}") from None
    if config.port:
        family = socket.AF_INET6 if ":" in config.host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((config.host, config.port))
            except OSError as e:
                raise CellConfigError(
                    f"field 'port': cannot listen on {config.host}:{config.port} ({e.strerror})"
                ) from None

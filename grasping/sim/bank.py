"""A bank of bin states: M captured bins that every model picks from once, so outcomes pair by state.

A state is every block of a bin at rest (type, scale, pose, mass, friction, colour): enough for any
process on any node to rebuild it exactly (``SimWorld.restore``: same heightmap, same pick outcome). The
states are taken along bin-clearing episodes of a scripted labeller, every ``stride``-th pick, so full
bins and half-cleared ones are both in the bank. Episode ``e`` is scene ``e`` of the bank's seed, so a
bank is the same whichever actors collected which episodes.

On disk a bank is one Parquet file, one row per block, with the sim config it was built under and a
digest per state in its metadata: a changed value or a truncated file is refused naming the file and
the state.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grasping.sim.blocks import BLOCK_TYPES
from grasping.sim.config import SimConfig
from grasping.sim.scene_state import BlockRecord

BANK_FILE = "bank.parquet"
FORMAT = "grasping-bank/1"
BANK_LABELLERS = ("human", "robot")
_EPISODE_PICK_CAP = 4
"""An episode is cut after this many picks per block (an exploring labeller can fail for long)."""
_FLOATS = ("scale", "px", "py", "pz", "qx", "qy", "qz", "qw", "mass_kg", "friction", "r", "g", "b", "a")


class BankError(ValueError):
    """A bank file that cannot be used: the message names the file and, where one is at fault, the state."""


@dataclass(frozen=True)
class BankState:
    """One banked bin."""

    index: int
    """Position in the bank (0-based): the id every model's pick on it is paired by."""
    episode: int
    """The labeller episode it was taken from (states of one episode share a bin: a cluster)."""
    pick: int
    """Picks the labeller had made in that episode before it (0: the full bin)."""
    blocks: tuple[BlockRecord, ...]


def sim_fingerprint(config: SimConfig) -> str:
    """Hash of a sim config: a bank is only valid for models judged in the cell it was built in."""
    blob = json.dumps(dataclasses.asdict(config), sort_keys=True, default=list)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _state_digest(blocks: Sequence[BlockRecord]) -> str:
    # repr of floats round-trips exactly, so the digest of a rebuilt state equals the captured one's
    blob = json.dumps(
        [[b.block_type, b.scale, *b.position, *b.quaternion, b.mass_kg, b.friction, *b.rgba] for b in blocks]
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def collect_episode(
    *, config: SimConfig, seed: int, episode: int, stride: int, labeller: str = "human", n_angles: int = 64
) -> list[BankState]:
    """The states of one labeller episode (scene ``episode`` of ``seed``) before every ``stride``-th pick;
    their ``index`` is -1 until a bank numbers them."""
    from grasping.episode import run_epoch
    from grasping.sim.cell import SimCell
    from grasping.sim.labellers import ExploringPolicy, HumanLikeOracle

    if labeller not in BANK_LABELLERS:
        raise ValueError(f"bank labeller={labeller!r}: allowed: {', '.join(BANK_LABELLERS)}")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"bank stride={stride!r}: must be an integer >= 1")
    states: list[BankState] = []
    rng = np.random.default_rng([seed, episode, 7919])
    with SimCell(config, seed=seed) as cell:
        cell.reset_scene(episode)
        if labeller == "human":
            labeller_policy = HumanLikeOracle(cell, rng=rng, n_angles=n_angles)
        else:
            labeller_policy = ExploringPolicy(cell, rng=rng, n_angles=n_angles)

        def capture_then_label(obs):  # noqa: ANN001, ANN202 - the Policy contract
            pick = int(obs.info["pick_index"])
            if pick % stride == 0:
                states.append(BankState(index=-1, episode=episode, pick=pick, blocks=cell.world.capture()))
            return labeller_policy(obs)

        run_epoch(cell, capture_then_label, max_picks=_EPISODE_PICK_CAP * config.n_blocks)
    return states


def number_states(episodes: Sequence[Sequence[BankState]], n_states: int) -> list[BankState]:
    """The first ``n_states`` states in episode order, numbered 0..n_states-1."""
    flat = [s for states in episodes for s in states][:n_states]
    return [dataclasses.replace(s, index=i) for i, s in enumerate(flat)]


def write_bank(path: Path, states: Sequence[BankState], *, config: SimConfig, seed: int, labeller: str) -> Path:
    """``states`` as one Parquet file (written next to ``path`` and renamed, so a crash never leaves half a bank)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols: dict[str, list] = {"state": [], "episode": [], "pick": [], "block_type": [], **{f: [] for f in _FLOATS}}
    for s in states:
        for b in s.blocks:
            cols["state"].append(s.index)
            cols["episode"].append(s.episode)
            cols["pick"].append(s.pick)
            cols["block_type"].append(b.block_type)
            for name, v in zip(_FLOATS, (b.scale, *b.position, *b.quaternion, b.mass_kg, b.friction, *b.rgba)):
                cols[name].append(float(v))
    meta = {
        "format": FORMAT,
        "sim_fingerprint": sim_fingerprint(config),
        "sim_config": json.dumps(dataclasses.asdict(config), default=list),
        "seed": str(seed),
        "labeller": labeller,
        "n_states": str(len(states)),
        # a state's blocks can be empty only if the labeller saw an empty bin, which run_epoch never picks
        "state_blocks": json.dumps([len(s.blocks) for s in states]),
        "state_episodes": json.dumps([s.episode for s in states]),
        "state_picks": json.dumps([s.pick for s in states]),
        "digests": json.dumps([_state_digest(s.blocks) for s in states]),
    }
    table = pa.table(cols).replace_schema_metadata(meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)
    return path


@dataclass(frozen=True)
class Bank:
    """A bank read back: its states and what it was built under."""

    path: Path
    states: tuple[BankState, ...]
    sim_fingerprint: str
    seed: int
    labeller: str

    def __len__(self) -> int:
        return len(self.states)


def read_bank(path: Path) -> Bank:
    """Read and check a bank file; a corrupt one raises ``BankError`` naming the file and the state."""
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        table = pq.read_table(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one message naming it
        raise BankError(f"bank {path}: not a readable Parquet file ({type(e).__name__}: {e})") from None
    raw = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    if raw.get("format") != FORMAT:
        raise BankError(f"bank {path}: format {raw.get('format')!r}, expected {FORMAT!r} (not a bank file?)")
    try:
        n = int(raw["n_states"])
        sizes, episodes, picks, digests = (
            json.loads(raw[k]) for k in ("state_blocks", "state_episodes", "state_picks", "digests")
        )
    except (KeyError, ValueError) as e:
        raise BankError(f"bank {path}: damaged metadata ({e})") from None
    if not (len(sizes) == len(episodes) == len(picks) == len(digests) == n):
        raise BankError(f"bank {path}: metadata lists {len(sizes)} states, n_states says {n}")
    cols = {name: table.column(name).to_pylist() for name in ("state", "block_type", *_FLOATS)}
    rows = len(cols["state"])
    if rows != sum(sizes):
        raise BankError(f"bank {path}: {rows} block rows, the states list {sum(sizes)}")
    states, start = [], 0
    for i, (size, episode, pick, digest) in enumerate(zip(sizes, episodes, picks, digests)):
        blocks = []
        for r in range(start, start + size):
            if cols["state"][r] != i:
                raise BankError(f"bank {path}: state {i}: row {r} belongs to state {cols['state'][r]}")
            if cols["block_type"][r] not in BLOCK_TYPES:
                raise BankError(f"bank {path}: state {i}: block type {cols['block_type'][r]!r} is unknown")
            v = [cols[f][r] for f in _FLOATS]
            if not all(isinstance(x, float) and math.isfinite(x) for x in v):
                raise BankError(f"bank {path}: state {i}: a block has a missing or non-finite value")
            scale, px, py, pz, qx, qy, qz, qw, mass, friction, *rgba = v
            if abs(math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw) - 1) > 1e-4 or mass <= 0 or friction < 0:
                raise BankError(f"bank {path}: state {i}: a block has a non-unit quaternion, mass <= 0 or friction < 0")
            blocks.append(
                BlockRecord(cols["block_type"][r], scale, (px, py, pz), (qx, qy, qz, qw), mass, friction, tuple(rgba))
            )  # type: ignore[arg-type]
        if _state_digest(blocks) != digest:
            raise BankError(f"bank {path}: state {i} does not match its digest (the file was changed or damaged)")
        states.append(BankState(index=i, episode=int(episode), pick=int(pick), blocks=tuple(blocks)))
        start += size
    return Bank(
        path=path,
        states=tuple(states),
        sim_fingerprint=raw["sim_fingerprint"],
        seed=int(raw["seed"]),
        labeller=raw.get("labeller", ""),
    )
